# make demo only: Stage I, shortened for the demo (about 20 minutes on 2 cores, install included);
# layered over bev_pretrain.yaml.
#   bev2pr bev fit --config configs/synthetic/bev_pretrain.yaml --config configs/synthetic/demo_stage1.yaml
# The same model and data; only the budget changes: 3 epochs (the same work on any machine) instead of 40
# minutes, 256×96 images (a training step 0.92 against 1.28 s at 352×128, benchmarks/bev.py), and no image
# augmentation, which pays off over 40 minutes, not over 3 epochs (on the demo's town: val mIoU 0.077 with it,
# 0.142 without). Stage II must see the same image size (demo_stage2.yaml).
trainer:
  max_time: null
  max_epochs: 3
  limit_predict_batches: 2              # bev predict: the first 8 test maps (the report draws 4), not 280
data:
  transform: {size: [256, 96]}
  augment: null
