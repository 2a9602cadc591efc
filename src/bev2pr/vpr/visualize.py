"""Pictures of Stage II retrievals: validation queries beside their top matches, hard queries first.

``BEV2PRModule(pictures=n)`` draws one after every validation (:meth:`bev2pr.vpr.BEV2PRModule.log_retrievals`:
TensorBoard and the run's ``pictures/``) from the recall metric's :class:`~bev2pr.eval.Rankings` and its
DataModule's images; the tiles and frames are :func:`bev2pr.eval.pictures.draw_retrievals`'.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from bev2pr.eval import Rankings
from bev2pr.eval.pictures import draw_retrievals, stack_rows


def retrieval_picture(rankings: Rankings, images: Any, n: int) -> np.ndarray | None:
    """RGB ``(H, W, 3)`` uint8 picture of ``n`` queries of ``rankings`` (hard ones first, in id order), each
    beside its ranked matches, framed green where a match is a positive; ``None`` without queries.

    Args:
        rankings: the queries' rankings (:meth:`bev2pr.eval.RecallAtK.rankings`), by index row.
        images: the DataModule's images by index row: ``images.item(row)["image"]``, ``(3, H, W)`` uint8 RGB
            (:class:`bev2pr.data.VPRDataModule`'s ``images``).
        n: how many queries.
    """
    if not len(rankings.query):
        return None
    order = np.argsort(rankings.difficulty != "hard", kind="stable")[:n]

    def rgb(row: int) -> np.ndarray:
        return images.item(int(row))["image"].permute(1, 2, 0).numpy().astype(np.uint8)

    rows = []
    for q in order:
        ranked = [int(r) for r in rankings.ranked[q] if r >= 0]
        rows.append(draw_retrievals(rgb(rankings.query[q]), [rgb(r) for r in ranked],
                                    rankings.hits[q][:len(ranked)].tolist(),
                                    query_label=f"query ({rankings.difficulty[q]})"))
    return stack_rows(rows)
