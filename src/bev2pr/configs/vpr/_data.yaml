# VPR-NuScenes on real nuScenes (paper §IV-A, §IV-C): 704×256 front images, tuples of one query,
# one positive and six negatives; validation scenes carved from train, test is the paper's protocol.
dataroot: data/nuscenes
version: v1.0-trainval
index_dir: data/nuscenes-index
transform: {size: [704, 256], crop_bottom: 0}
batch_size: 4
n_positives: 1
n_negatives: 6
val_fraction: 0.15
num_workers: 8
cache_dir: data/cache
