"""Stage II: the two-stream BEV²PR network, its loss, the frozen-feature cache, the LightningModule and the
reader of its checkpoints.

Models never import ``bev2pr.data``: :class:`BEV2PRModule` receives batches and the index from its
DataModule.
"""
from bev2pr.vpr.augment import BEVAugment, BEVMotionAugment, BEVRangeCut
from bev2pr.vpr.cache import FrozenFeatureCache, state_dict_sha256
from bev2pr.vpr.checkpoint import (
    CheckpointError,
    Stage1Checkpoint,
    Stage2Checkpoint,
    load_stage1,
    read_stage1_checkpoint,
    read_stage2_checkpoint,
)
from bev2pr.vpr.loss import MultiHeadTripletLoss, TripletFilter, TupleMiner, tuple_labels
from bev2pr.vpr.mining import HardNegativeSampler
from bev2pr.vpr.module import BEV2PRModule
from bev2pr.vpr.net import BEV2PRNet, Descriptors
from bev2pr.vpr.refinement import FeatureRefinement, InvertedResidual

__all__ = ["BEV2PRModule", "BEV2PRNet", "BEVAugment", "BEVMotionAugment", "BEVRangeCut", "CheckpointError",
           "Descriptors", "FeatureRefinement", "FrozenFeatureCache", "HardNegativeSampler", "InvertedResidual",
           "MultiHeadTripletLoss",
           "Stage1Checkpoint", "Stage2Checkpoint", "TripletFilter", "TupleMiner", "load_stage1",
           "read_stage1_checkpoint", "read_stage2_checkpoint", "state_dict_sha256", "tuple_labels"]
