"""Data: devkit reading, the VPR-NuScenes index, datasets, transforms and DataModules."""
from bev2pr.data.geometry import BEVGrid, bev_from_camera, camera_from_bev, camera_heading, image_position
from bev2pr.data.index import (
    IndexConfig,
    VPRIndex,
    build_index,
    build_index_arrays,
    pair_difficulty,
    positive_pairs,
    query_difficulty,
)
from bev2pr.data.reading import (
    CONDITIONS,
    DatasetError,
    FrontCameraSamples,
    condition_from_description,
    read_front_camera,
)
from bev2pr.data.transforms import ResizeCrop

__all__ = [
    "CONDITIONS",
    "BEVGrid",
    "BEVPretrainDataModule",
    "DatasetError",
    "FrontCameraSamples",
    "IndexConfig",
    "ResizeCrop",
    "VPRDataModule",
    "VPRIndex",
    "bev_from_camera",
    "build_index",
    "build_index_arrays",
    "camera_from_bev",
    "camera_heading",
    "condition_from_description",
    "image_position",
    "pair_difficulty",
    "positive_pairs",
    "query_difficulty",
    "read_front_camera",
]


def __getattr__(name: str):
    # DataModules import the BEV rasteriser, which imports this package's geometry: load them lazily.
    if name in ("BEVPretrainDataModule", "VPRDataModule"):
        from bev2pr.data import datamodules

        return getattr(datamodules, name)
    raise AttributeError(f"module 'bev2pr.data' has no attribute {name!r}")
