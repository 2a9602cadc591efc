# Table 3, NetVLAD with BEV: BEV²PR with the NetVLAD visual stream.
trainer: _trainer.yaml
data: _data.yaml
model:
  stage1_checkpoint: runs/bev_pretrain   # the run of `bev2pr bev fit --config configs/bev/pretrain.yaml`: its best checkpoint
  aggregator: netvlad
  aggregator_kwargs: {num_clusters: 8, local_dim: 64}   # 512-d visual + 128-d structural = 640
  structural: true
  share_bottom: true
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch, SiLU): the paper's §IV-B
