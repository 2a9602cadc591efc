"""Evaluation: recall@k with the VPR-NuScenes protocol."""
from bev2pr.eval.recall import Rankings, RecallAtK, RetrievalGroundTruth

__all__ = ["Rankings", "RecallAtK", "RetrievalGroundTruth"]
