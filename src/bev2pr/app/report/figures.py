"""Figures of ``bev2pr report``: recall@N curves, retrieval examples and Stage I's BEV maps.

Figures are drawn on matplotlib's Agg canvas without pyplot (no global backend is changed) and every PNG is
written atomically (temporary sibling + rename).
"""
from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from bev2pr.app.report.runs import RECALL_N, SUBSETS, BEVExample, ReportError, RunResult, recall_curves
from bev2pr.utils.io import write_bytes_atomic, write_image_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

SUBSET_TITLES = {"whole": "Whole", "easy": "Easy", "semi_hard": "Semi-Hard", "hard": "Hard"}


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as PNG to ``path`` at the figure's dpi, atomically. A figure on an Agg canvas (those of this
    module) is rendered once and encoded by OpenCV, several times faster than ``savefig`` for photo grids."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if isinstance(fig.canvas, FigureCanvasAgg):
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        write_image_atomic(Path(path), np.ascontiguousarray(rgba[..., 2::-1]), strict=True)
    else:
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        write_bytes_atomic(Path(path), buf.getvalue(), strict=True)
    return Path(path)


def plot_recall_curves(runs: Sequence[RunResult], path: str | Path | None = None) -> Figure:
    """Recall@N for N = 1..25, one line per run (solid: w/ BEV, dashed: w/o), one panel each for Whole, Easy,
    Semi-Hard and Hard. Written as PNG to ``path`` when given; returns the Figure."""
    fig = _new_figure(4.2 * len(SUBSETS), 3.8)
    axes = fig.subplots(1, len(SUBSETS), sharey=True)
    colors = [f"C{i % 10}" for i in range(len(runs))]
    for ax, s in zip(axes, SUBSETS):
        shown = 0
        for r, c in zip(runs, colors):
            y = recall_curves(r)[s]
            if np.isfinite(y).any():
                ax.plot(RECALL_N, y, color=c, linestyle="-" if r.structural else "--", marker=".",
                        label=f"{r.name} ({r.queries(s)} q.)")
                shown += 1
        if not shown:
            ax.text(0.5, 0.5, "no queries", transform=ax.transAxes, ha="center", va="center")
        ax.set_title(SUBSET_TITLES[s])
        ax.set_xlabel("N")
        ax.set_xlim(1, RECALL_N[-1])
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        if shown:
            ax.legend(fontsize=7, loc="lower right")
    axes[0].set_ylabel("Recall@N (%)")
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig


def example_queries(run: RunResult, n: int = 4) -> np.ndarray:
    """``(≤ n,)`` index rows of the queries to show: the first ``n`` hard test queries in index order, filled
    up with semi-hard then easy ones when the test split has fewer hard ones (deterministic)."""
    diff = np.asarray(run.index["difficulty"]).astype(str)[run.rows]
    out = np.concatenate([run.rows[diff == d] for d in ("hard", "semi_hard", "easy")])
    return out[:n]


def retrievals(run: RunResult, queries: Sequence[int] | np.ndarray, k: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The top-``k`` test samples of each query, as recall ranks them (:attr:`RunResult.rankings`): L2
    distance, nearest first, the query's own scene (itself included) excluded.

    Args:
        queries: ``(Q,)`` index rows of test queries (test samples with a positive in the test split),
            ``k`` ≤ 25.

    Returns:
        ``(Q, k)`` int64 index rows (``-1`` where fewer than ``k`` remain) and ``(Q, k)`` bool, True for a positive.
    """
    queries = np.asarray(queries, dtype=np.int64).reshape(-1)
    ranked = run.rankings
    if ranked is None:
        raise ReportError(f"run {run.path} holds no rankings: load it with load_run")
    if not 1 <= k <= RECALL_N[-1]:
        raise ReportError(f"k must lie in 1..{RECALL_N[-1]}, got {k}")
    at = {int(q): i for i, q in enumerate(ranked.query)}
    missing = [int(q) for q in queries if int(q) not in at]
    if missing:
        raise ReportError(f"index row {missing[0]} is not a test query of {run.path} (a test sample with a positive "
                          f"in the test split)")
    sel = [at[int(q)] for q in queries]
    width = ranked.ranked.shape[1]
    top = -np.ones((len(queries), k), np.int64)
    is_pos = np.zeros((len(queries), k), bool)
    top[:, :min(k, width)] = ranked.ranked[sel, :k]
    is_pos[:, :min(k, width)] = ranked.hits[sel, :k]
    return top, is_pos


def _thumbnail(run: RunResult, row: int, width: int) -> np.ndarray:
    path = Path(run.dataroot) / str(run.index["image"][row])
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        where = "does not exist" if not Path(run.dataroot).is_dir() else "holds no readable image " + str(path)
        raise ReportError(f"cannot read {path}: the images of {run.path} come from data.dataroot {run.dataroot} "
                          f"(config.yaml), which {where}; run the report where that path is valid")
    h, w = img.shape[:2]
    if w > width:
        img = cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    return img[..., ::-1]


def plot_retrievals(runs: Sequence[RunResult], path: str | Path | None = None, n_queries: int = 4, k: int = 5,
                    thumb_width: int = 240) -> Figure:
    """For the :func:`example_queries` of each run (hard first): the query image and its top-``k`` test images
    (:func:`retrievals`), framed green for a positive, red otherwise. One row per query and run (the runs of one
    query next to each other). Written as PNG to ``path`` when given; returns the Figure."""
    plan = []
    per_run = [(r, example_queries(r, n_queries)) for r in runs]
    for i in range(max((len(q) for _, q in per_run), default=0)):
        for r, qs in per_run:
            if i < len(qs):
                plan.append((r, int(qs[i])))
    fig = _new_figure(2.4 * (k + 1), 1.75 * max(len(plan), 1) + 0.5)
    if not plan:
        fig.text(0.5, 0.5, "no test queries", ha="center", va="center")
    else:
        axes = np.asarray(fig.subplots(len(plan), k + 1, squeeze=False))
        queries = {id(r): [int(v) for v in qs] for r, qs in per_run}
        top = {id(r): retrievals(r, qs, k) for r, qs in per_run}
        for (r, q), ax_row in zip(plan, axes):
            rows, pos = (a[queries[id(r)].index(q)] for a in top[id(r)])
            diff = SUBSET_TITLES.get(str(r.index["difficulty"][q]), str(r.index["difficulty"][q]))
            cells = [(q, None, f"{r.name}\nquery ({diff})")]
            cells += [(int(c), bool(p), f"#{j + 1} {'positive' if p else 'not positive'}")
                      for j, (c, p) in enumerate(zip(rows, pos))]
            for ax, (row, positive, title) in zip(ax_row, cells + [(-1, None, "")] * (k + 1 - len(cells))):
                ax.set_xticks([])
                ax.set_yticks([])
                if row < 0:
                    ax.set_axis_off()
                    continue
                ax.imshow(_thumbnail(r, row, thumb_width))
                ax.set_title(title, fontsize=7)
                color = "black" if positive is None else ("#1a9e3a" if positive else "#d62728")
                for spine in ax.spines.values():
                    spine.set_color(color)
                    spine.set_linewidth(1 if positive is None else 4)
        fig.suptitle(f"Top-{k} test images of each query (hard ones first; its own scene excluded): "
                     f"green frame = positive, red = not", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_bev(examples: Sequence[BEVExample], path: str | Path | None = None, threshold: float = 0.5) -> np.ndarray:
    """Ground truth beside prediction (:func:`bev2pr.bev.visualize.draw_bev`) for each example, stacked top to
    bottom with the sample token above each. Returns the ``(H, W, 3)`` RGB uint8 picture; written as PNG to
    ``path`` when given."""
    from bev2pr.bev.visualize import draw_bev

    tiles = []
    for ex in examples:
        pic = draw_bev(ex.gt, ex.pred, threshold=threshold, classes=ex.classes)
        cap = np.full((22, pic.shape[1], 3), 255, np.uint8)
        cv2.putText(cap, ex.token, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.vstack([cap, pic]))
    if not tiles:
        tiles = [np.full((40, 400, 3), 255, np.uint8)]
        cv2.putText(tiles[0], "no predictions", (6, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    width = max(t.shape[1] for t in tiles)
    pic = np.vstack([np.pad(t, ((0, 0), (0, width - t.shape[1]), (0, 0)), constant_values=255) for t in tiles])
    if path is not None:
        write_image_atomic(Path(path), np.ascontiguousarray(pic[..., ::-1]), strict=True)
    return pic


__all__ = ["example_queries", "plot_bev", "plot_recall_curves", "plot_retrievals", "retrievals", "save_figure"]
