"""Training-free references of ``bev2pr report``: where the trained rows stand.

On the test split of the first run's index, scored with the same recall as the runs
(:func:`~bev2pr.app.report.runs.split_recall`):

- **floor**: each image as a 32×18 grey thumbnail (:func:`bev2pr.eval.references.thumbnail_descriptor`);
- **pooling**: each Stage I run's predicted maps (``predictions/`` of ``bev2pr bev predict``, the whole test split)
  pooled to 3×10×10, untrained (:func:`~bev2pr.eval.references.pooled_map_descriptor`): what Stage II starts from;
- **ceiling**: the ground-truth rasters pooled alike: what a perfect Stage I would give this descriptor;
- **ImageNet trunk**, where a Stage I run started from ImageNet weights (``model.weights: imagenet``): that trunk
  as it was before any training, block 16 GeM-pooled (p = 3) and L2-normalised
  (:func:`imagenet_gem_descriptors`), on the images at the run's input size: what appearance alone gives.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from bev2pr.aggregators.gem import gem_pool
from bev2pr.app.report.runs import ReportError, RunResult, Stage1Run, class_titles, split_recall
from bev2pr.backbone import EfficientNetTrunk, WeightsError, imagenet_trunk
from bev2pr.eval.references import MAP_GRID, l2_rows, pooled_map_descriptor, thumbnail_descriptor
from bev2pr.geometry import CLASSES
from bev2pr.runs.layout import config_section
from bev2pr.runs.predictions import read_bev_map, read_tokens

FLOOR = "floor: 32×18 grey thumbnail (no training)"
CEILING = "ceiling: ground-truth BEV 3×10×10 (no training)"
#: The ImageNet reference's row, by trunk.
IMAGENET_GEM = "ImageNet trunk {trunk}, GeM of block 16 (no training)"


def imagenet_gem_descriptors(trunk: str, images: Sequence[torch.Tensor], batch_size: int = 16,
                             p: float = 3.0) -> np.ndarray:
    """``(N, 320)`` L2-normalised GeM (``p``) of block 16 of ``trunk`` with its ImageNet weights, untrained, for
    ``(3, H, W)`` uint8 images (one size): the appearance reference. Raises WeightsError where the weights
    cannot be had."""
    model = EfficientNetTrunk("imagenet", with_head=False, trunk=trunk).eval()
    out = []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            f16 = model(torch.stack(list(images[start:start + batch_size])))["block16"]
            out.append(gem_pool(f16.float(), p).numpy())
    return l2_rows(np.concatenate(out))


def imagenet_trunks(stage1: Sequence[Stage1Run]) -> list[str]:
    """The trunks of the Stage I runs that started from ImageNet weights (``model.weights: imagenet``), once each."""
    trunks = (imagenet_trunk(config_section(s.config, "model")) for s in stage1)
    return list(dict.fromkeys(t for t in trunks if t))


def pooling_name(stage1: Stage1Run) -> str:
    """``Stage I's predicted maps, 3×10×10 (no training): bev_synthetic/version_0`` (C×10×10 for a Stage I of C
    classes, which the name lists when they are not all three)."""
    classes = "" if set(stage1.classes) == set(CLASSES) else f", {class_titles(stage1.classes)}"
    return (f"Stage I's predicted maps, {len(stage1.classes)}×{MAP_GRID}×{MAP_GRID} (no training): "
            f"{stage1.path.parent.name}/{stage1.path.name}{classes}")


@dataclass
class Reference:
    """A training-free descriptor's test-split recall (percent, keys as :attr:`RunResult.recall`)."""

    name: str
    recall: dict[str, float]

    def recall_at(self, subset: str, k: int) -> float:
        """Recall@k in percent of ``subset`` (``whole``, ``easy``, ``semi_hard``, ``hard``); NaN without queries."""
        return self.recall[f"recall@{k}" if subset == "whole" else f"{subset}/recall@{k}"]


def _score(name: str, run: RunResult, desc: np.ndarray) -> Reference:
    return Reference(name, split_recall(run.index, run.rows, l2_rows(desc))[0])


def load_references(run: RunResult, stage1: Sequence[Stage1Run] = ()) -> tuple[list[Reference], list[str]]:
    """The floor, then each Stage I's pooling, then (with a Stage I run, whose rasters are the ground truth) the
    ceiling and the ImageNet trunk of each Stage I that started from one, on ``run``'s test split; and a note for
    each pooling left out because its Stage I predicted part of the test split only (it says the command that
    predicts the whole), and for an ImageNet trunk whose weights cannot be had.

    Raises:
        ReportError: an unreadable image; a Stage I run whose index lacks a test sample of ``run``.
    """
    samples = run.index.samples(run.dataroot)
    thumbs = []
    for i in run.rows:
        path = samples.image_path(int(i))
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise ReportError(f"cannot read image {path} of run {run.path}'s test split (the floor reference)")
        thumbs.append(thumbnail_descriptor(gray))
    out, notes = [_score(FLOOR, run, np.stack(thumbs))], []
    tokens = [str(t) for t in run.index.tokens[run.rows]]
    for s in stage1:
        fix = s.fix()  # one look for the checkpoint, not one a sample
        have = set(read_tokens(s.predictions, fix))
        missing = [t for t in tokens if t not in have]
        if missing:
            notes.append(f"{pooling_name(s)}: left out, its predictions/ hold {len(tokens) - len(missing)} of the "
                         f"{len(tokens)} test samples; {fix} (without --trainer.limit_predict_batches)")
            continue
        maps = [read_bev_map(s.predictions, t, fix) for t in tokens]
        out.append(_score(pooling_name(s), run, np.stack([pooled_map_descriptor(m) for m in maps])))
    if stage1:
        gt = stage1[0]
        absent = [t for t in tokens if not gt.has(t)]
        if absent:
            raise ReportError(f"--stage1 {gt.path}: its index lacks test sample {absent[0]} of run {run.path}: give "
                              f"a Stage I run of the same data")
        out.append(_score(CEILING, run, np.stack([pooled_map_descriptor(gt.ground_truth(t)) for t in tokens])))
        trunks = imagenet_trunks(stage1)
        if trunks:
            images = [gt.datamodule.images.item(gt.row_of[t])["image"] for t in tokens]
            for trunk in trunks:
                name = IMAGENET_GEM.format(trunk=trunk)
                try:
                    out.append(_score(name, run, imagenet_gem_descriptors(trunk, images)))
                except WeightsError as err:  # B0's weights come from the hub: a report offline goes on without
                    notes.append(f"{name}: left out, {err}")
    return out, notes


__all__ = ["CEILING", "FLOOR", "IMAGENET_GEM", "Reference", "imagenet_gem_descriptors", "imagenet_trunks",
           "load_references", "pooling_name"]
