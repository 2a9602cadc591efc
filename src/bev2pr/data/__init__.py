"""Data: devkit reading, the VPR-NuScenes index, BEV ground truth, datasets, transforms and DataModules.

``data/`` reads datasets and knows no model; the shared vocabulary it uses lives in
:mod:`bev2pr.geometry` (frames, grid, classes) and :mod:`bev2pr.protocol` (conditions, difficulty, splits).
"""

from bev2pr.utils.lazy import lazy_exports

_EXPORTS = {
    "BEVPretrainDataModule": "datamodules",
    "VPRDataModule": "datamodules",
    "KITTIOdometryDataModule": "kitti",
    "DatasetError": "errors",
    "BEVGroundTruth": "ground_truth",
    "MapGeometry": "ground_truth",
    "RasterConfig": "ground_truth",
    "rasterize_bev": "ground_truth",
    "IndexConfig": "index",
    "VPRIndex": "index",
    "build_index": "index",
    "build_index_arrays": "index",
    "positive_pairs": "index",
    "ConditionWarning": "reading",
    "FrontCameraSamples": "reading",
    "read_front_camera": "reading",
    "ImageAugment": "transforms",
    "ResizeCrop": "transforms",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = [
    "BEVGroundTruth",
    "BEVPretrainDataModule",
    "ConditionWarning",
    "KITTIOdometryDataModule",
    "DatasetError",
    "FrontCameraSamples",
    "ImageAugment",
    "IndexConfig",
    "MapGeometry",
    "RasterConfig",
    "ResizeCrop",
    "VPRDataModule",
    "VPRIndex",
    "build_index",
    "build_index_arrays",
    "positive_pairs",
    "rasterize_bev",
    "read_front_camera",
]
