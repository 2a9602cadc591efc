"""Data: devkit reading, the VPR-NuScenes index, BEV ground truth, datasets, transforms and DataModules.

``data/`` reads datasets and knows no model; the shared vocabulary it uses lives in
:mod:`bev2pr.geometry` (frames, grid, classes) and :mod:`bev2pr.protocol` (conditions, difficulty, splits).
"""
from bev2pr.data.datamodules import BEVPretrainDataModule, VPRDataModule
from bev2pr.data.errors import DatasetError
from bev2pr.data.ground_truth import BEVGroundTruth, MapGeometry, RasterConfig, rasterize_bev
from bev2pr.data.index import IndexConfig, VPRIndex, build_index, build_index_arrays, positive_pairs
from bev2pr.data.reading import ConditionWarning, FrontCameraSamples, read_front_camera
from bev2pr.data.transforms import ResizeCrop

__all__ = [
    "BEVGroundTruth",
    "BEVPretrainDataModule",
    "ConditionWarning",
    "DatasetError",
    "FrontCameraSamples",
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
