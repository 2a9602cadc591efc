# Stage I on real nuScenes, the paper's settings (§IV-C): 704×256 input, Adam 1e-3 / 1e-7, 40 epochs.
#   bev2pr index --dataroot data/nuscenes --out data/nuscenes-index     (once)
#   bev2pr bev fit --config configs/bev/pretrain.yaml
seed_everything: 0
trainer:
  max_epochs: 40
  precision: 16-mixed
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: bev_pretrain}
model:
  classes: [lane_divider, ped_crossing, lane_boundary]
  weights: imagenet          # the paper: ImageNet; offline, a local timm efficientnet_b0 file
  lr: 1.0e-3
  weight_decay: 1.0e-7
  pos_weight: 2.13
data:
  dataroot: data/nuscenes
  version: v1.0-trainval
  index_dir: data/nuscenes-index
  transform: {size: [704, 256], crop_bottom: 0}
  batch_size: 8
  num_workers: 8
  cache_dir: data/cache
  val_fraction: 0.15                    # the validation scenes, left out of training: the same carve as Stage II
