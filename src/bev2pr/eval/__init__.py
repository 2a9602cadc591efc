"""Evaluation: recall@k with the VPR-NuScenes protocol (and per-group tables, e.g. KITTI's sequences), and recall
by radius for your own database and query sets."""
from bev2pr.eval.fusion import FusionWeightSearch
from bev2pr.eval.radius import RadiusProtocol, RadiusResults, evaluate_by_radius, radius_positives, recall_table
from bev2pr.eval.recall import Rankings, RecallAtK, RetrievalGroundTruth, group_table
from bev2pr.eval.streams import stream_overlap

__all__ = ["FusionWeightSearch", "RadiusProtocol", "RadiusResults", "Rankings", "RecallAtK", "RetrievalGroundTruth",
           "evaluate_by_radius", "group_table", "radius_positives", "recall_table", "stream_overlap"]
