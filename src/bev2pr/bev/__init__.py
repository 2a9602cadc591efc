"""BEV: the camera-to-BEV model of Stage I, its training module, and pictures of BEV maps.

Models never import ``bev2pr.data``: they receive tensors (see :class:`BEVPretrainModule`).
"""
from bev2pr.bev.lift import DepthBins, VoxelPooling, frustum, lift
from bev2pr.bev.model import BEVEncoder, BEVHead, CameraToBEV, DepthContextHead
from bev2pr.bev.module import BEVPretrainModule
from bev2pr.bev.visualize import draw_bev, draw_bev_on_image

__all__ = ["BEVEncoder", "BEVHead", "BEVPretrainModule", "CameraToBEV", "DepthBins", "DepthContextHead",
           "VoxelPooling", "draw_bev", "draw_bev_on_image", "frustum", "lift"]
