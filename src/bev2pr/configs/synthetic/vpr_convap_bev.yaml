# Stage II, Conv-AP with BEV (BEV²PR), on the default synthetic town, sized for a CPU (2 cores).
#   bev2pr bev fit --config configs/synthetic/bev_pretrain.yaml          (Stage I first)
#   bev2pr vpr fit --config configs/synthetic/vpr_convap_bev.yaml
# The frozen parts' outputs are cached once (model.feature_cache_dir), so an epoch trains only the visual top,
# the aggregator and the layout's residual. Numbers on this town say the pipeline works, not how
# bev2pr does on real roads.
seed_everything: 0
trainer:
  max_epochs: 3                         # benchmarks/vpr_quality.py's --epochs: on this town 8 epochs
                                        # score lower than 3 (README, "Stage II")
  precision: 32-true
  deterministic: true                   # the same digits from a run repeated on one machine: without it CPU
                                        # index_put(accumulate=True), the backward of tensor indexing, adds in
                                        # threads' order (docs/reproduce.md)
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: vpr_convap_bev}
model:
  stage1_checkpoint: runs/bev_synthetic           # the best checkpoint of its newest version_<n>/
  aggregator: convap
  aggregator_kwargs: {s1: 2, s2: 2}     # 4×11 block-16 map at 352×128 → 85·4 = 340-d + 300-d structural
  structural: true
  share_bottom: true
  visual_head: true                 # blocks 12–16 + conv_head/bn2 (1280 ch): the paper's §IV-B
  visual_weights: imagenet          # conv_head from the trunk's ImageNet weights, as the paper's (Stage I's Lite0:
                                    # the lite0 extra's file, no network); blocks 12–16 are Stage I's
  # Synthetic-town deviations from the paper (configs/vpr/ keeps the paper's; configs/README.md says what each
  # bought): the structural stream reads Stage I's predicted map and keeps where its lines lie (MapLayout: the
  # map on a 10×10 grid, blurred, plus a learned residual that starts at zero; the paper's refinement → GeM
  # drops the position). The fusion is the paper's: two learned scalars, w_v = w_s = 1 at the start.
  bev_tap: map
  structural_dim: 300                   # 3 classes × 10 × 10
  structural_layout: {grid: 10, hidden: 32}
  lr: 1.0e-4                            # the paper's 1e-5 is for 40 epochs of real nuScenes
  new_lr: null                          # lr for every part, as the paper: at 1e-3 the randomly initialised
                                        # conv_head and aggregator unlearn in the first epoch what Stage I's
                                        # features hold (docs/experiments.md, 2026-12-21)
  feature_cache_dir: data/cache/vpr
data:
  dataroot: data/synth
  index_dir: data/synth-index
  transform: {size: [352, 128]}
  batch_size: 8
  n_negatives: 6
  val_fraction: 0.15
  load_images: false                    # the model reads the cache
  num_workers: 0
  pin_memory: false
  cache_dir: data/cache
