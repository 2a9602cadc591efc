"""BEV: ground-truth rasters and pictures (the camera-to-BEV model arrives with Stage I)."""
from bev2pr.bev.rasterize import CLASSES, BEVGroundTruth, MapGeometry, RasterConfig, rasterize_bev
from bev2pr.bev.visualize import draw_bev, draw_bev_on_image

__all__ = ["CLASSES", "BEVGroundTruth", "MapGeometry", "RasterConfig", "draw_bev", "draw_bev_on_image",
           "rasterize_bev"]
