# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: auto
  strategy: auto
  devices: auto
  num_nodes: 1
  precision: 32-true
  logger: false
  callbacks: null
  fast_dev_run: false
  max_epochs: 100
  min_epochs: null
  max_steps: -1
  min_steps: null
  max_time: 00:00:40:00
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: null
  check_val_every_n_epoch: 1
  num_sanity_val_steps: null
  log_every_n_steps: 10
  enable_checkpointing: null
  enable_progress_bar: null
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  classes:
  - lane_divider
  - ped_crossing
  - lane_boundary
  weights: none
  depth:
    start: 4.0
    stop: 45.0
    step: 1.0
  context_channels: 64
  splat_factor: 2
  encoder_channels:
  - 32
  - 64
  - 128
  z_range:
  - -10.0
  - 10.0
  ground_prior: true
  frustum_upsample: 2
  pos_weight: 2.13
  lr: 0.001
  weight_decay: 1.0e-07
  grad_clip_norm: 5.0
  iou_threshold: 0.5
  pictures: 4
  channels_last: false
data:
  dataroot: data/synth
  version: v1.0-trainval
  index_dir: data/synth-index
  index:
    dist_m: 10.0
    angle_deg: 30.0
    ahead_m: 25.0
    seed: 0
    test_fraction: 0.3
  transform:
    size:
    - 352
    - 128
    crop_bottom: 0
  raster:
    line_width_m: 0.5
    size_m: 50.0
    resolution: 0.25
  batch_size: 4
  num_workers: 2
  pin_memory: false
  cache_dir: data/cache
  strict_conditions: false
  augment:
    scale:
    - 0.9
    - 1.1
    rotate_deg: 5.4
    shift: 0.05
    flip: 0.5
    brightness: 0.5
    contrast: 0.3
    saturation: 0.3
  seed: 0
  val_fraction: 0.15
checkpoint:
  dirpath: null
  filename: epoch{epoch:03d}-val_miou{val/miou:.4f}
  monitor: val/miou
  verbose: false
  save_last: false
  save_top_k: 1
  save_on_exception: false
  save_weights_only: false
  mode: max
  auto_insert_metric_name: false
  every_n_train_steps: null
  train_time_interval: null
  every_n_epochs: null
  save_on_train_epoch_end: null
  enable_version_counter: false
last_checkpoint:
  dirpath: null
  filename: last
  monitor: null
  verbose: false
  save_last: null
  save_top_k: 1
  save_on_exception: false
  save_weights_only: false
  mode: min
  auto_insert_metric_name: true
  every_n_train_steps: null
  train_time_interval: null
  every_n_epochs: null
  save_on_train_epoch_end: null
  enable_version_counter: false
prediction_writer:
  output_dir: null
optimizer: null
lr_scheduler: null
ckpt_path: runs/bench/bev_synthetic/s1a/checkpoints/epoch020-val_miou0.2561.ckpt
verbose: true
weights_only: null
