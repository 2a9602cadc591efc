# Table 4 ③: structural stream, bottom not BEV-pretrained, read as *no sharing*: the structural stream keeps
# the whole frozen Stage I model (its own trunk), the visual stream an ImageNet trunk (two trunks at inference).
trainer: _trainer.yaml
data: _data.yaml
model:
  stage1_checkpoint: runs/bev_pretrain   # the run of `bev2pr bev fit --config configs/bev/pretrain.yaml`: its best checkpoint
  aggregator: convap
  aggregator_kwargs: {s1: 2, s2: 2}   # 512-d + 128-d
  structural: true
  share_bottom: false
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch, SiLU): the paper's §IV-B
  visual_weights: imagenet    # offline: a local timm efficientnet_b0 file
  train_visual_bottom: true
