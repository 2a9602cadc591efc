# The synthetic-town layer of every paper row: `bev2pr vpr fit --config configs/vpr/<row>.yaml --config
# configs/synthetic/table.yaml` trains the row's model options (aggregator, streams, bottom) on the recipe of
# vpr_convap_bev.yaml: the default town at 352×128, 3 epochs from cached frozen features, lr 1e-4 for every
# part, the layout structural stream. make table3 / table4 / table5 run it (docs/results.md). Numbers on this
# town say the pipeline works, not how bev2pr does on real roads.
#   Table 3's rows without BEV also take table_stage1_bottom.yaml, MixVPR's take table_mixvpr.yaml, Table 5's a
#   structural_dim of 100 per class of their Stage I (configs/README.md, "the paper's tables on the town").
seed_everything: 0
trainer:
  max_epochs: 3
  precision: 32-true
  deterministic: true                   # the same digits from a run repeated on one machine (docs/reproduce.md)
  log_every_n_steps: 10
model:
  stage1_checkpoint: runs/bev_synthetic  # the best checkpoint of its newest version_<n>/ (make passes last.ckpt)
  visual_weights: imagenet              # the ImageNet weights of Stage I's trunk (Lite0: the lite0 extra's file,
                                        # no network): conv_head, and the whole trunk of the rows with a trunk
                                        # of their own (Table 4 ①, ③), as the paper's
  bev_tap: map                          # the synthetic structural stream (configs/README.md): Stage I's map on a
  structural_dim: 300                   # 10×10 grid plus a learned residual, 3 classes × 100 = 300-d
  structural_layout: {grid: 10, hidden: 32}
  lr: 1.0e-4
  new_lr: null
  feature_cache_dir: data/cache/vpr
data:
  dataroot: data/synth
  version: v1.0-trainval
  index_dir: data/synth-index
  transform: {size: [352, 128], crop_bottom: 0}
  batch_size: 8
  n_positives: 1
  n_negatives: 6
  val_fraction: 0.15
  load_images: false                    # the model reads the feature cache (its own trunk reads the image cache)
  num_workers: 0
  pin_memory: false
  cache_dir: data/cache
