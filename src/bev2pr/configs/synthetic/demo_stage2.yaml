# make demo only: Stage II, shortened for the demo (about 20 minutes on 2 cores, install included);
# layered over vpr_convap.yaml or vpr_convap_bev.yaml.
#   bev2pr vpr fit --config configs/synthetic/vpr_convap_bev.yaml --config configs/synthetic/demo_stage2.yaml
# The same method; 2 epochs instead of 3, on the demo Stage I's 256×96 images (demo_stage1.yaml).
trainer:
  max_epochs: 2
data:
  transform: {size: [256, 96]}
