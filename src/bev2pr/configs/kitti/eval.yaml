# KITTI generalisation (paper Table 6): a Stage II model trained on VPR-NuScenes, tested on KITTI 00/02/05/06.
#   bev2pr vpr test --config configs/kitti/eval.yaml --ckpt_path runs/table3_mixvpr_bev/version_0/checkpoints/last.ckpt
# --ckpt_path (a Stage II checkpoint of `bev2pr vpr fit`) is yours to give: with it the model's settings below
# are replaced by the checkpoint's own, and its weights are tested. Without it the model is the untrained one
# the `model:` section describes (the paper's row: MixVPR with BEV), on the Stage I checkpoint
# model.stage1_checkpoint: numbers that say nothing.
# Protocol (BEVPlace's, which the paper follows): per sequence the frames before the split point are the
# database, the later ones the queries; a positive is a database frame closer than 5 m in the ground plane;
# queries without one are left out and counted. Prints R@1/5/10 per sequence and their mean, and the queries
# kept / left out; writes the same table to the run folder's test_recall.md.
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: kitti_eval}
model:
  stage1_checkpoint: runs/bev_pretrain          # only without --ckpt_path
  aggregator: mixvpr
  aggregator_kwargs: {in_h: 8, in_w: 22, out_rows: 4}   # 512-d visual + 128-d structural = 640
  structural: true
  share_bottom: true
data:
  class_path: bev2pr.data.kitti.KITTIOdometryDataModule
  init_args:
    root: data/kitti                             # sequences/XX/{image_2/*.png,calib.txt}, poses/XX.txt
    sequences: ["00", "02", "05", "06"]          # quoted: YAML reads 00 as the number 0
    split_points: {"00": 3000, "02": 3400, "05": 1000, "06": 600}   # BEVPlace's: first query frame
    positive_radius_m: 5.0
    transform: {size: [704, 256], crop_bottom: 0}   # 1241x376 -> 845x256, sides cropped
    camera_height_m: 1.65                        # the level camera's height, for the BEV extrinsics
    batch_size: 16
    num_workers: null                            # null: the usable cores, at most 8
