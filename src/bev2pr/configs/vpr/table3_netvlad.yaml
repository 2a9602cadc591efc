# Table 3, NetVLAD without BEV: the plain single-stream network on an ImageNet EfficientNet-B0.
trainer: _trainer.yaml
data: _data.yaml
model:
  aggregator: netvlad
  aggregator_kwargs: {num_clusters: 10, local_dim: 64}   # 640-d
  structural: false
  share_bottom: false
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch, SiLU): the paper's §IV-B
  visual_weights: imagenet    # offline: a local timm efficientnet_b0 file
  train_visual_bottom: true
