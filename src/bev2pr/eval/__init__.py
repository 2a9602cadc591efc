"""Evaluation: recall@k with the VPR-NuScenes protocol (and per-group tables, e.g. KITTI's sequences)."""
from bev2pr.eval.recall import Rankings, RecallAtK, RetrievalGroundTruth, group_table

__all__ = ["Rankings", "RecallAtK", "RetrievalGroundTruth", "group_table"]
