"""Evaluation: recall@k with the VPR-NuScenes protocol."""
from bev2pr.eval.recall import RecallAtK, RetrievalGroundTruth

__all__ = ["RecallAtK", "RetrievalGroundTruth"]
