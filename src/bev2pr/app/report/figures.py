"""Figures of ``bev2pr report``: recall@N curves, retrieval examples and Stage I's BEV maps.

The recall curves are drawn on matplotlib's Agg canvas without pyplot (no global backend is changed); the photo
grids are composed with OpenCV, captions in bands of their own (:func:`bev2pr.eval.pictures.text_band`), so no
text lies over an image or another caption. Every PNG is written atomically (temporary sibling + rename).
"""
from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from bev2pr.app.report.runs import RECALL_N, SUBSETS, BEVExample, ReportError, RunResult, recall_curves
from bev2pr.protocol import CONDITION_TITLES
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


def _thumbnail(run: RunResult, row: int) -> np.ndarray:
    """The RGB image of index row ``row`` (as stored; the pictures scale it)."""
    path = Path(run.dataroot) / str(run.index["image"][row])
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        where = "does not exist" if not Path(run.dataroot).is_dir() else "holds no readable image " + str(path)
        raise ReportError(f"cannot read {path}: the images of {run.path} come from data.dataroot {run.dataroot} "
                          f"(config.yaml), which {where}; run the report where that path is valid")
    return img[..., ::-1]


#: The kinds of query of ``retrieval_examples.png`` for a pair of runs (w/o BEV, w/ BEV), in the picture's order:
#: (key, title), by whether each run's first retrieval is a positive.
PAIR_KINDS: tuple[tuple[str, str], ...] = (
    ("miss_to_hit", "BEV turns a miss into a hit"), ("hit_to_miss", "BEV turns a hit into a miss"),
    ("both_hit", "A hit of both"), ("both_miss", "A miss of both"))
#: The kinds for one run without a partner.
SINGLE_KINDS: tuple[tuple[str, str], ...] = (("hit", "A hit"), ("miss", "A miss"))
_SPREAD_ORDER = ("hard", "semi_hard", "easy")


@dataclass
class ExampleChoice:
    """The queries of ``retrieval_examples.png`` (:func:`choose_examples`).

    Attributes:
        runs: the runs shown side by side: ``(w/o BEV, w/ BEV)`` of one Stage I and seed, or one run.
        kinds: ``(key, title)`` of each kind, in the picture's order (:data:`PAIR_KINDS` or :data:`SINGLE_KINDS`).
        members: kind → ``(M,)`` int64 index rows of all its test queries, ascending.
        shown: kind → ``(≤ n,)`` int64 index rows of the queries shown, in the picture's order.
    """

    runs: tuple[RunResult, ...]
    kinds: tuple[tuple[str, str], ...]
    members: dict[str, np.ndarray]
    shown: dict[str, np.ndarray]


def _top1_hits(run: RunResult) -> dict[int, bool]:
    ranked = run.rankings
    if ranked is None:
        raise ReportError(f"run {run.path} holds no rankings: load it with load_run")
    first = ranked.hits[:, 0] if ranked.hits.shape[1] else np.zeros(len(ranked.query), bool)
    return {int(q): bool(h) for q, h in zip(ranked.query, first)}


def spread(rows: np.ndarray, difficulty: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` of ``rows`` (index rows, ascending), spread out: the difficulties take turns (hard, semi-hard,
    easy, while each has rows left), and the ``m`` rows taken of a difficulty are the middle ones of ``m`` equal
    parts of its rows in index order (so that they come from different scenes). ``difficulty`` is the index's
    column. Returns them hard first, each difficulty in index order."""
    groups = {d: rows[difficulty[rows] == d] for d in _SPREAD_ORDER}
    take = dict.fromkeys(_SPREAD_ORDER, 0)
    while sum(take.values()) < n and any(take[d] < len(groups[d]) for d in _SPREAD_ORDER):
        for d in _SPREAD_ORDER:
            if take[d] < len(groups[d]) and sum(take.values()) < n:
                take[d] += 1
    out = [groups[d][[int((j + 0.5) * len(groups[d]) / take[d]) for j in range(take[d])]]
           for d in _SPREAD_ORDER if take[d]]
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)


def choose_examples(runs: Sequence[RunResult], n: int = 2) -> ExampleChoice:
    """The queries that ``retrieval_examples.png`` shows, deterministically.

    With a pair of runs (:func:`~bev2pr.app.report.tables.delta_pairs`, the first: w/o and w/ BEV of one
    aggregator, Stage I and seed), every test query falls in one kind of :data:`PAIR_KINDS` by whether each run's
    first retrieval is a positive (R@1); without a pair, the first run's queries are hits or misses
    (:data:`SINGLE_KINDS`). Of each kind, :func:`spread` picks up to ``n``."""
    from bev2pr.app.report.tables import delta_pairs

    pairs = delta_pairs(runs)
    shown_runs = (pairs[0][1], pairs[0][2]) if pairs else (runs[0],)
    hits = [_top1_hits(r) for r in shown_runs]
    if len(hits) == 2 and hits[0].keys() != hits[1].keys():
        raise ReportError(f"runs {shown_runs[0].path} and {shown_runs[1].path} have other test queries: their "
                          f"descriptors come from other indexes")
    queries = np.array(sorted(hits[0]), np.int64)
    if len(hits) == 2:
        kinds = PAIR_KINDS
        of = {(False, True): "miss_to_hit", (True, False): "hit_to_miss", (True, True): "both_hit",
              (False, False): "both_miss"}
        kind = np.array([of[hits[0][int(q)], hits[1][int(q)]] for q in queries])
    else:
        kinds = SINGLE_KINDS
        kind = np.array(["hit" if hits[0][int(q)] else "miss" for q in queries])
    difficulty = np.asarray(shown_runs[0].index["difficulty"]).astype(str)
    members = {k: queries[kind == k] for k, _ in kinds}
    return ExampleChoice(shown_runs, kinds, members, {k: spread(members[k], difficulty, n) for k, _ in kinds})


def choice_lines(choice: ExampleChoice) -> list[str]:
    """What ``retrieval_examples.png`` shows, for ``results.md``: the runs, then each kind with its count of test
    queries and the samples shown (token, scene, condition, difficulty)."""
    index = choice.runs[0].index
    cond = np.asarray(index["condition"]).astype(str)
    diff = np.asarray(index["difficulty"]).astype(str)
    total = sum(len(m) for m in choice.members.values())
    side = " beside ".join(f"{r.name} (`{r.path}`)" for r in choice.runs)
    lines = [f"Retrieval examples (retrieval_examples.png): {side}; each query's first "
             f"{'retrievals of each run' if len(choice.runs) == 2 else 'retrievals'}, by R@1:"]
    for key, title in choice.kinds:
        shown = ", ".join(f"{index.tokens[q]} ({index['scene_name'][q]}, {CONDITION_TITLES.get(cond[q], cond[q])}, "
                          f"{SUBSET_TITLES.get(diff[q], diff[q]).lower()})" for q in choice.shown[key])
        lines.append(f"- {title}: {len(choice.members[key])} of {total} test queries"
                     + (f"; shown: {shown}" if shown else ""))
    return lines


_TILE_H = 90
_GAP = 6
_QUERY_FRAME = (60, 60, 60)


def _query_block(choice: ExampleChoice, q: int, k: int, desc_row: Sequence[dict[int, int]], cond: np.ndarray,
                 xy: np.ndarray) -> np.ndarray:
    """One query's row: the query, then each run's top ``k`` (framed green for a positive, red otherwise), each
    tile with its caption below. ``desc_row``: each run's index row → descriptor row; ``cond``, ``xy``: the index's
    conditions and ``(N, 2)`` image positions."""
    from bev2pr.eval.pictures import RIGHT, WRONG, framed, text_band

    run0 = choice.runs[0]
    index = run0.index
    diff = str(index["difficulty"][q])
    tile = framed(_thumbnail(run0, q), _TILE_H, _QUERY_FRAME)
    width = tile.shape[1]
    cells = [np.vstack([tile, text_band([f"query, {SUBSET_TITLES.get(diff, diff).lower()}",
                                         f"{CONDITION_TITLES.get(cond[q], cond[q])}, {index['scene_name'][q]}"],
                                        width)])]
    for run, at in zip(choice.runs, desc_row):
        rows, pos = retrievals(run, [q], k)
        gap = np.full((cells[0].shape[0], 3 * _GAP, 3), 255, np.uint8)
        gap[:, 3 * _GAP // 2] = 160  # a line between the query and each run's retrievals
        cells.append(gap)
        for j, (m, p) in enumerate(zip(rows[0], pos[0])):
            if m < 0:
                continue
            m = int(m)
            dist = float(np.linalg.norm(run.descriptors[at[m]] - run.descriptors[at[q]]))
            img = framed(_thumbnail(run, m), _TILE_H, RIGHT if p else WRONG)
            img = cv2.resize(img, (width, img.shape[0])) if img.shape[1] != width else img
            caption = text_band([f"#{j + 1} {'positive' if p else 'not positive'}",
                                 f"{CONDITION_TITLES.get(cond[m], cond[m])}, "
                                 f"{np.linalg.norm(xy[m] - xy[q]):.0f} m, d {dist:.2f}"], width,
                                colors=[tuple(int(c * 0.8) for c in (RIGHT if p else WRONG)), (0, 0, 0)])
            cells.append(np.vstack([img, caption]))
            cells.append(np.full((cells[0].shape[0], _GAP, 3), 255, np.uint8))
    return np.hstack(cells)


def plot_retrievals(runs: Sequence[RunResult], path: str | Path | None = None, n_queries: int = 2,
                    k: int = 3, choice: ExampleChoice | None = None) -> np.ndarray:
    """``retrieval_examples.png``: for the queries of :func:`choose_examples` (up to ``n_queries`` of each kind),
    the query and the top ``k`` test images of each run side by side (w/o BEV left, w/ BEV right), under a
    header per kind. Captions below each image give the query's difficulty, condition and scene, and each
    retrieval's rank, whether it is a positive, its condition, its distance from the query in metres and its
    descriptor distance ``d``; nothing is drawn over another. ``choice``: the queries, when the caller has them
    already (:func:`choose_examples` of ``runs`` and ``n_queries``). Returns the ``(H, W, 3)`` RGB uint8 picture;
    written as PNG to ``path`` when given."""
    from bev2pr.eval.pictures import text_band

    if not 1 <= k <= RECALL_N[-1]:
        raise ReportError(f"k must lie in 1..{RECALL_N[-1]}, got {k}")
    choice = choice or choose_examples(runs, n_queries)
    index = choice.runs[0].index
    desc_row = [{int(r): i for i, r in enumerate(run.rows)} for run in choice.runs]
    cond = np.asarray(index["condition"]).astype(str)
    xy = np.stack([np.asarray(index["x"], np.float64), np.asarray(index["y"], np.float64)], 1)
    blocks = {key: [_query_block(choice, int(q), k, desc_row, cond, xy) for q in choice.shown[key]]
              for key, _ in choice.kinds}
    width = max([b.shape[1] for bs in blocks.values() for b in bs], default=800)
    total = sum(len(m) for m in choice.members.values())
    names = "  |  ".join(f"{'right' if i else 'left'}: {r.name}, top {k}" for i, r in enumerate(choice.runs)) \
        if len(choice.runs) == 2 else f"{choice.runs[0].name}, top {k}"
    parts = [text_band([f"Test queries and their first {k} retrievals (own scene excluded): green frame = positive, "
                        f"red = not; d = descriptor distance", names], width, scale=0.5, line_height=20)]
    for key, title in choice.kinds:
        head = f"{title}: {len(choice.members[key])} of {total} queries"
        parts.append(text_band([head + ("" if len(choice.shown[key]) else " (none to show)")], width, scale=0.5,
                               line_height=22, background=225))
        for block in blocks[key]:
            parts += [np.pad(block, ((_GAP, _GAP), (0, width - block.shape[1]), (0, 0)), constant_values=255)]
    pic = np.vstack(parts)
    if path is not None:
        write_image_atomic(Path(path), np.ascontiguousarray(pic[..., ::-1]), strict=True)
    return pic


def plot_bev(examples: Sequence[BEVExample], path: str | Path | None = None, threshold: float = 0.5) -> np.ndarray:
    """Ground truth beside prediction (:func:`bev2pr.bev.visualize.draw_bev`) for each example, stacked top to
    bottom, each under a caption with its scene, condition and sample token and each class's IoU (cells
    ``≥ threshold``, :meth:`BEVExample.iou`). Returns the ``(H, W, 3)`` RGB uint8 picture; written as PNG to
    ``path`` when given."""
    from bev2pr.bev.visualize import draw_bev
    from bev2pr.eval.pictures import text_band

    tiles = []
    for ex in examples:
        pic = draw_bev(ex.gt, ex.pred, threshold=threshold, classes=ex.classes)
        iou = ", ".join(f"{c.replace('_', ' ')} {v:.2f}" if np.isfinite(v) else f"{c.replace('_', ' ')} n/a"
                        for c, v in ex.iou(threshold).items())
        where = ", ".join(x for x in (ex.scene, CONDITION_TITLES.get(ex.condition, ex.condition)) if x)
        tiles.append(np.vstack([text_band([f"{where}{', ' if where else ''}sample {ex.token}",
                                           f"IoU: {iou}"], pic.shape[1]), pic]))
    if not tiles:
        tiles = [text_band(["no predictions"], 400)]
    width = max(t.shape[1] for t in tiles)
    pic = np.vstack([np.pad(t, ((0, 6), (0, width - t.shape[1]), (0, 0)), constant_values=255) for t in tiles])
    if path is not None:
        write_image_atomic(Path(path), np.ascontiguousarray(pic[..., ::-1]), strict=True)
    return pic


__all__ = ["PAIR_KINDS", "SINGLE_KINDS", "ExampleChoice", "choice_lines", "choose_examples", "plot_bev",
           "plot_recall_curves", "plot_retrievals", "retrievals", "save_figure", "spread"]
