# Stage II, Conv-AP with BEV (BEV²PR), on the default synthetic town, sized for a CPU (2 cores).
#   bev2pr bev fit --config configs/synthetic/bev_pretrain.yaml          (Stage I first)
#   bev2pr vpr fit --config configs/synthetic/vpr_convap_bev.yaml
# The frozen parts' outputs are cached once (model.feature_cache_dir), so an epoch trains only the visual top,
# the aggregator, the refinement and the fusion. Numbers on this town say the pipeline works, not how
# bev2pr does on real roads.
seed_everything: 0
trainer:
  max_epochs: 8                         # from cached frozen features: benchmarks/vpr_quality.py's --epochs
  precision: 32-true
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: vpr_convap_bev}
model:
  stage1_checkpoint: runs/bev_synthetic/version_0/checkpoints/last.ckpt
  aggregator: convap
  aggregator_kwargs: {s1: 2, s2: 2}     # 4×11 block-16 map at 352×128 → 128·4 = 512-d + 128-d structural
  structural: true
  share_bottom: true
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch, SiLU): the paper's §IV-B
  # Documented deviations from the paper's structural stream (the configs/vpr/ rows keep the paper's):
  # refine Stage I's predicted map (50×50 at 1 m) instead of the 13×13 bottleneck, divided by its own mean
  # strength (night and rain maps are fainter, not elsewhere), moved by a random camera motion while training
  # (positives lie up to 10 m and 30° apart) and, half of the time, cut at a random range of at least 10 m
  # (at night Stage I sees the near lines only, while its maps of its own training images show all), and
  # pooled with a 4×4 Conv-AP instead of GeM, which keeps where the road's lines lie.
  # benchmarks/vpr_quality.py on this town: see README, "Stage II".
  bev_tap: map
  normalize_bev: true
  bev_augment: {shift_m: 2.0, yaw_deg: 10.0, range_m: 10.0, range_p: 0.5}
  structural_aggregator: convap
  structural_aggregator_kwargs: {s1: 4, s2: 4}
  lr: 1.0e-4                            # the paper's 1e-5 is for 40 epochs of real nuScenes
  new_lr: 1.0e-3                        # the randomly initialised parts
  feature_cache_dir: data/cache/vpr
data:
  dataroot: data/synth
  index_dir: data/synth-index
  transform: {size: [352, 128]}
  batch_size: 8
  n_negatives: 6
  val_fraction: 0.15
  hard_positive_fraction: 0.5           # half of the tuples pair a query with an other-light positive (deviation)
  load_images: false                    # the model reads the cache
  num_workers: 0
  pin_memory: false
  cache_dir: data/cache
