# Table 5 ①: no BEV classes, the Conv-AP baseline (= Table 4 ①).
trainer: _trainer.yaml
data: _data.yaml
model:
  aggregator: convap
  aggregator_kwargs: {s1: 2, s2: 2}   # 640-d
  structural: false
  share_bottom: false
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch, SiLU): the paper's §IV-B
  visual_weights: imagenet    # offline: a local timm efficientnet_b0 file
  train_visual_bottom: true
