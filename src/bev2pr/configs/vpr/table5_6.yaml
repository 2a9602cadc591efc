# Table 5 ⑥: BEV²PR (Conv-AP) on a Stage I model trained on [lane_divider, lane_boundary]:
#   bev2pr bev fit --config configs/bev/pretrain.yaml --model.classes='[lane_divider, lane_boundary]'
trainer: _trainer.yaml
data: _data.yaml
model:
  stage1_checkpoint: runs/bev_pretrain_div_bound   # its Stage I run (configs/README.md: class subsets)
  aggregator: convap
  aggregator_kwargs: {s1: 2, s2: 2}   # 512-d visual + 128-d structural = 640
  structural: true
  share_bottom: true
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch, SiLU): the paper's §IV-B
