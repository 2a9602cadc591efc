"""``bev2pr report``: the paper's Table 3, recall@N curves and retrieval pictures from Stage II run folders.

A top-level wiring module (like :mod:`bev2pr.cli`): it reads run folders of the LightningCLI, the
VPR-NuScenes index, the test-split descriptors that ``bev2pr vpr predict --data.predict_split test``
writes, and computes recall with :class:`bev2pr.eval.RecallAtK` — the numbers ``bev2pr vpr test`` logs.

A run folder is ``runs/<name>/version_<n>/`` with ``config.yaml`` (``data.dataroot``, ``data.index_dir``,
``model.aggregator``, ``model.structural``) and ``predictions/descriptors.npy`` ``(N, D)`` float32 +
``predictions/tokens.csv`` (row ``i`` = descriptor ``i``). ``runs/<name>/`` stands for its newest
``version_<n>/`` that holds descriptors (else its newest). Relative paths in ``config.yaml`` are read from
the current folder, else from the folder the run was launched in (the logger's relative ``save_dir``
above the run folder).

Library, for scripts and notebooks::

    from bev2pr.report import load_runs, results_table, plot_recall_curves, plot_retrievals
    runs = load_runs(["runs/vpr_convap", "runs/vpr_convap_bev"])
    print(results_table(runs))
    plot_recall_curves(runs, "recall_at_n.png")    # returns the matplotlib Figure
    plot_retrievals(runs, "retrieval_examples.png")

Figures are drawn on matplotlib's Agg canvas without pyplot (no global backend is changed) and every
file is written atomically (temporary sibling + rename); :func:`write_report` writes the whole report
folder as one atomic output (see :func:`bev2pr.utils.io.atomic_output_dir`).
"""
from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import yaml

from bev2pr.geometry import CLASSES
from bev2pr.protocol import DIFFICULTIES
from bev2pr.utils.io import atomic_output_dir, write_bytes_atomic, write_image_atomic, write_text_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from bev2pr.data.index import VPRIndex
    from bev2pr.eval.recall import Rankings

#: The ranks N of the recall curves (``recall@N`` for N = 1..25).
RECALL_N: tuple[int, ...] = tuple(range(1, 26))
#: Query subsets of the curves: all test queries, then each difficulty.
SUBSETS: tuple[str, ...] = ("whole", *DIFFICULTIES)
SUBSET_TITLES = {"whole": "Whole", "easy": "Easy", "semi_hard": "Semi-Hard", "hard": "Hard"}
#: Column groups of the paper's Table 3, in its order, with their short names.
TABLE_SUBSETS: tuple[tuple[str, str], ...] = (("whole", "Whole"), ("easy", "E"), ("hard", "H"), ("semi_hard", "SH"))
#: The ranks of the table.
TABLE_K: tuple[int, ...] = (1, 5, 10)
#: How the paper writes the built-in aggregators (plugins keep their registry name).
AGGREGATOR_NAMES = {"spoc": "SPoC", "netvlad": "NetVLAD", "gem": "GeM", "convap": "Conv-AP",
                    "eigenplaces": "EigenPlaces", "mixvpr": "MixVPR"}
REPORT_FILES = ("results.md", "results.csv", "recall_at_n.png", "retrieval_examples.png", "bev_examples.png")


class ReportError(ValueError):
    """A run folder, config or prediction file that the report cannot use; the message says what would do."""


@dataclass
class RunResult:
    """One Stage II run, its test-split descriptors and their recall.

    Attributes:
        path: the run folder (``runs/<name>/version_<n>``), as given.
        name: the row name in tables and legends.
        aggregator: ``model.aggregator`` of the config (registry name).
        structural: ``model.structural`` (the BEV stream, "w/ BEV").
        config: the whole ``config.yaml``.
        dataroot: ``data.dataroot``, resolved (images are read from it).
        index: the VPR-NuScenes index of the run (``data.index_dir``).
        rows: ``(N,)`` int64 index rows of the test split, ascending, each once.
        descriptors: ``(N, D)`` float32; row ``i`` describes index row ``rows[i]``.
        recall: :meth:`RecallAtK.compute` with k = 1..25, as floats (percent): ``recall@k``,
            ``<subset>/recall@k`` for ``easy``, ``semi_hard``, ``hard`` (NaN without queries), ``queries``
            and ``<subset>/queries``.
        rankings: :meth:`RecallAtK.rankings` behind ``recall``: each query's first 25 test samples.
    """

    path: Path
    name: str
    aggregator: str
    structural: bool
    config: dict
    dataroot: Path
    index: VPRIndex
    rows: np.ndarray
    descriptors: np.ndarray
    recall: dict[str, float] = field(default_factory=dict)
    rankings: Rankings | None = None

    def recall_at(self, subset: str, k: int) -> float:
        """Recall@k in percent of ``subset`` (``whole``, ``easy``, ``semi_hard``, ``hard``); NaN without queries."""
        key = f"recall@{k}" if subset == "whole" else f"{subset}/recall@{k}"
        if key not in self.recall:
            raise KeyError(f"no {key} in the recall of {self.path}: subsets {', '.join(SUBSETS)}, k 1..{RECALL_N[-1]}")
        return self.recall[key]

    def queries(self, subset: str = "whole") -> int:
        """Number of test queries of ``subset``."""
        return int(self.recall["queries" if subset == "whole" else f"{subset}/queries"])


# --- run folders ----------------------------------------------------------------------------------------------

def _version_dirs(folder: Path) -> list[Path]:
    found = []
    for d in folder.iterdir():
        m = re.fullmatch(r"version_(\d+)", d.name)
        if m and d.is_dir():
            found.append((int(m.group(1)), d))
    return [d for _, d in sorted(found)]


def find_run(path: str | Path) -> Path:
    """The run folder of ``path``: ``runs/<name>/version_<n>/`` itself, or for ``runs/<name>/`` its newest
    ``version_<n>/`` holding ``predictions/descriptors.npy`` (else its newest ``version_<n>/``).

    Raises:
        ReportError: ``path`` is missing, or is no run folder (no ``config.yaml``, no ``version_<n>/``).
    """
    p = Path(path)
    want = ("give runs/<name>/version_<n>/ as `bev2pr vpr fit` writes it, or runs/<name>/ for its newest version")
    if not p.is_dir():
        raise ReportError(f"run folder {p} does not exist{' (it is a file)' if p.exists() else ''}; {want}")
    if (p / "config.yaml").is_file():
        return p
    versions = [d for d in _version_dirs(p) if (d / "config.yaml").is_file()]
    if not versions:
        raise ReportError(f"{p} is not a run folder: it holds no config.yaml and no version_<n>/ folder with one; "
                          f"{want}")
    with_desc = [d for d in versions if (d / "predictions" / "descriptors.npy").is_file()]
    return (with_desc or versions)[-1]


def read_config(run: Path) -> dict:
    """``run/config.yaml`` as a dict (one :class:`ReportError` if it is unreadable or not a mapping)."""
    path = Path(run) / "config.yaml"
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ReportError(f"{path} is not valid YAML ({str(err).splitlines()[0]}); it is written by the "
                          f"LightningCLI (`bev2pr vpr fit`): was it edited by hand or cut short?") from None
    except OSError as err:
        raise ReportError(f"cannot read {path}: {err.strerror}") from None
    if not isinstance(cfg, dict):
        raise ReportError(f"{path} must be a YAML mapping (the LightningCLI's config with model: and data:), "
                          f"got {type(cfg).__name__}")
    return cfg


def _section(cfg: dict, name: str) -> dict:
    sec = cfg.get(name)
    if isinstance(sec, dict) and isinstance(sec.get("init_args"), dict):  # class_path / init_args form
        sec = sec["init_args"]
    return sec if isinstance(sec, dict) else {}


def _launch_dir(run: Path, cfg: dict) -> Path | None:
    """The folder a run was launched from: its run folder minus ``<save_dir>/<name>/version_<n>`` when the
    logger's ``save_dir`` was relative (``runs`` → three levels up); ``None`` when unknown."""
    logger = _section(_section(cfg, "trainer"), "logger")
    save_dir = logger.get("save_dir")
    if not isinstance(save_dir, str) or not save_dir or Path(save_dir).is_absolute() or ".." in Path(save_dir).parts:
        return None
    parts = Path(save_dir).parts
    save = Path(run).absolute().parent.parent
    if save.parts[len(save.parts) - len(parts):] != parts:
        return None
    return Path(*save.parts[:len(save.parts) - len(parts)])


def _resolve(value: str, run: Path, cfg: dict) -> Path:
    """A path of ``config.yaml``: absolute as is; relative from the current folder if it exists there, else
    from the run's launch folder if it exists there, else from the current folder."""
    p = Path(value).expanduser()
    if p.is_absolute() or p.exists():
        return p
    launch = _launch_dir(run, cfg)
    if launch is not None and (launch / p).exists():
        return launch / p
    return p


def _checkpoint(run: Path) -> str:
    ckpts = Path(run) / "checkpoints"
    if (ckpts / "last.ckpt").is_file():
        return str(ckpts / "last.ckpt")
    found = sorted(ckpts.glob("*.ckpt")) if ckpts.is_dir() else []
    return str(found[0]) if found else str(ckpts / "last.ckpt")


def predict_command(run: str | Path) -> str:
    """The command that writes ``run/predictions/descriptors.npy`` and ``tokens.csv`` of the test split."""
    run = Path(run)
    return (f"bev2pr vpr predict --config {run / 'config.yaml'} --ckpt_path {_checkpoint(run)} "
            f"--data.predict_split test --prediction_writer.output_dir {run / 'predictions'}")


def default_name(aggregator: str, structural: bool) -> str:
    """``"Conv-AP w/ BEV"``: the paper's aggregator name and the structural stream."""
    return f"{AGGREGATOR_NAMES.get(aggregator, aggregator)} {'w/' if structural else 'w/o'} BEV"


def _read_tokens(path: Path, fix: str) -> list[str]:
    try:
        with open(path, newline="") as f:
            lines = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as err:
        raise ReportError(f"cannot read {path} ({getattr(err, 'strerror', None) or err}); {fix}") from None
    if not lines or lines[0] != ["token"]:
        raise ReportError(f"{path}: line 1 must be the header 'token' (one sample_data token a line); {fix}")
    tokens = []
    for line, rec in enumerate(lines[1:], start=2):
        if not rec:
            continue  # a blank line
        if len(rec) != 1 or not rec[0]:
            raise ReportError(f"{path}: line {line} must hold one sample_data token, got {','.join(rec)!r}; {fix}")
        tokens.append(rec[0])
    return tokens


def _load_index(run: Path, cfg: dict) -> VPRIndex:
    from bev2pr.data.errors import DatasetError
    from bev2pr.data.index import IndexConfig, VPRIndex, build_index
    from bev2pr.data.reading import read_front_camera

    data = _section(cfg, "data")
    where = f"{Path(run) / 'config.yaml'}"
    raw = data.get("index") or {}
    try:
        expect = IndexConfig(**raw) if isinstance(raw, dict) else None
        if expect is not None:
            expect.validate()
    except (TypeError, ValueError) as err:
        raise ReportError(f"{where}: data.index is not an index configuration ({err})") from None
    try:
        if data.get("index_dir"):
            return VPRIndex.load(_resolve(str(data["index_dir"]), run, cfg), expect=expect)
        if not data.get("dataroot"):
            raise ReportError(f"{where} names neither data.index_dir nor data.dataroot: the report needs the index "
                              f"of the run's data")
        root = _resolve(str(data["dataroot"]), run, cfg)
        return build_index(read_front_camera(root, str(data.get("version") or "v1.0-trainval")),
                           expect or IndexConfig())
    except DatasetError as err:
        raise ReportError(f"run {run} (the index of {where}): {err}") from None


def load_run(path: str | Path, name: str | None = None) -> RunResult:
    """Load one Stage II run and compute its test-split recall (k = 1..25), as ``bev2pr vpr test`` does.

    Args:
        path: ``runs/<name>/version_<n>/`` or ``runs/<name>/`` (see :func:`find_run`).
        name: row name (default :func:`default_name` of the config's aggregator and structural stream).

    Raises:
        ReportError: not a run folder, a config without ``model.aggregator`` (e.g. a Stage I run), missing or
            malformed predictions (the message gives the ``bev2pr vpr predict`` command), predictions of another
            index, of another split or of part of the test split, NaN descriptors.
    """
    import torch

    from bev2pr.eval.recall import RecallAtK, RetrievalGroundTruth

    run = find_run(path)
    cfg = read_config(run)
    model, data = _section(cfg, "model"), _section(cfg, "data")
    where = run / "config.yaml"
    if "aggregator" not in model:
        stage1 = " — it looks like a Stage I run (`bev2pr bev`): give it as --stage1" if "classes" in model else ""
        raise ReportError(f"{where} is not the config of a Stage II run (`bev2pr vpr fit`): it lacks "
                          f"model.aggregator{stage1}")
    aggregator = str(model["aggregator"])
    structural = model.get("structural", True)  # BEV2PRModule's default
    if not isinstance(structural, bool):
        raise ReportError(f"{where}: model.structural must be true or false, got {structural!r}")
    pred = run / "predictions"
    desc_path, tok_path = pred / "descriptors.npy", pred / "tokens.csv"
    fix = f"write them with: {predict_command(run)}"
    for p in (desc_path, tok_path):
        if not p.is_file():
            raise ReportError(f"run {run} has no test-split descriptors ({p} is missing); {fix}")
    index = _load_index(run, cfg)
    dataroot = _resolve(str(data.get("dataroot") or index.meta.get("dataroot") or "."), run, cfg)
    try:
        desc = np.load(desc_path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise ReportError(f"{desc_path} is not a readable .npy array ({err}); {fix}") from None
    if desc.ndim != 2 or not np.issubdtype(desc.dtype, np.floating) or desc.shape[1] == 0:
        raise ReportError(f"{desc_path} must hold (N, D) floating-point descriptors, got {desc.dtype} {desc.shape}; "
                          f"{fix}")
    tokens = _read_tokens(tok_path, fix)
    if not tokens:
        raise ReportError(f"{tok_path} lists no sample: the prediction saw no data; {fix}")
    if len(tokens) != len(desc):
        raise ReportError(f"{tok_path} lists {len(tokens)} tokens but {desc_path} holds {len(desc)} descriptors: "
                          f"files of two predictions; {fix}")
    row_of = {t: i for i, t in enumerate(index.tokens)}
    unknown = [t for t in tokens if t not in row_of]
    if unknown:
        raise ReportError(f"{tok_path} names sample {unknown[0]} (and {len(unknown) - 1} more) that the run's index "
                          f"lacks: the descriptors were predicted on other data than data.index_dir of {where}; {fix}")
    rows = np.array([row_of[t] for t in tokens], dtype=np.int64)
    rows, first = np.unique(rows, return_index=True)
    desc = np.asarray(desc[first], dtype=np.float32)
    test = np.asarray(index["split"])[rows] == "test"
    if not test.any():
        splits = ", ".join(sorted(set(np.asarray(index["split"])[rows].tolist())))
        raise ReportError(f"{desc_path} holds descriptors of the {splits} split, none of the test split; {fix}")
    rows, desc = rows[test], desc[test]
    all_test = index.rows("test")
    if len(rows) != len(all_test):
        missing = np.setdiff1d(all_test, rows)
        raise ReportError(f"{desc_path} holds descriptors of {len(rows)} of the {len(all_test)} test samples "
                          f"(the first missing: {index.tokens[missing[0]]}); recall needs the whole test split: "
                          f"predict it without --trainer.limit_predict_batches: {predict_command(run)}")
    metric = RecallAtK(RetrievalGroundTruth.from_index(index), k=RECALL_N)
    try:
        metric.update(torch.from_numpy(desc), torch.from_numpy(rows))
        recall = {k: float(v) for k, v in metric.compute().items()}
        rankings = metric.rankings()
    except ValueError as err:
        raise ReportError(f"{desc_path}: {err}") from None
    return RunResult(run, name or default_name(aggregator, structural), aggregator, structural, cfg, dataroot, index,
                     rows, desc, recall, rankings)


def load_runs(paths: Sequence[str | Path], names: Sequence[str] | None = None) -> list[RunResult]:
    """:func:`load_run` of each path; ``names`` gives the row names (one per path). Default names that
    repeat get their run folder appended (``Conv-AP w/ BEV (vpr_convap_bev/version_1)``)."""
    paths = list(paths)
    if not paths:
        raise ReportError("give at least one Stage II run folder")
    if names is not None and len(names) != len(paths):
        raise ReportError(f"--names gives {len(names)} name(s) for {len(paths)} run(s); give one name per RUN, in "
                          f"the same order")
    runs = [load_run(p, None if names is None else names[i]) for i, p in enumerate(paths)]
    if names is None:
        seen = [r.name for r in runs]
        for r in runs:
            if seen.count(r.name) > 1:
                r.name = f"{r.name} ({r.path.parent.name}/{r.path.name})"
    return runs


# --- numbers --------------------------------------------------------------------------------------------------

def recall_curves(run: RunResult, n: Sequence[int] = RECALL_N) -> dict[str, np.ndarray]:
    """Recall@N in percent for every ``N`` in ``n`` (default 1..25): ``{subset: (len(n),) float64}`` for
    ``whole``, ``easy``, ``semi_hard``, ``hard`` (NaN where a subset has no queries)."""
    return {s: np.array([run.recall_at(s, k) for k in n], dtype=np.float64) for s in SUBSETS}


def delta_pairs(runs: Sequence[RunResult]) -> list[tuple[str, RunResult, RunResult]]:
    """``(row name, without-BEV run, with-BEV run)`` for each aggregator with exactly one run of each kind."""
    out = []
    for agg in dict.fromkeys(r.aggregator for r in runs):
        without = [r for r in runs if r.aggregator == agg and not r.structural]
        with_ = [r for r in runs if r.aggregator == agg and r.structural]
        if len(without) == 1 and len(with_) == 1:
            out.append((f"Δ {AGGREGATOR_NAMES.get(agg, agg)} (w/ − w/o BEV)", without[0], with_[0]))
    return out


def results_rows(runs: Sequence[RunResult]) -> list[dict[str, Any]]:
    """The table as dicts: ``method``, ``run`` (folder; ``""`` for Δ), ``aggregator``, ``structural``
    (``None`` for Δ), ``<subset>/R@<k>`` for the subsets of :data:`TABLE_SUBSETS` and k in :data:`TABLE_K`
    (percent), and ``<subset>/queries``. One row per run, then a Δ row (with-BEV minus without-BEV) per
    aggregator that has exactly one run of each (:func:`delta_pairs`)."""
    rows: list[dict[str, Any]] = []
    for r in runs:
        row: dict[str, Any] = {"method": r.name, "run": str(r.path), "aggregator": r.aggregator,
                               "structural": r.structural}
        for s, _ in TABLE_SUBSETS:
            for k in TABLE_K:
                row[f"{s}/R@{k}"] = r.recall_at(s, k)
        for s, _ in TABLE_SUBSETS:
            row[f"{s}/queries"] = r.queries(s)
        rows.append(row)
    for name, without, with_ in delta_pairs(runs):
        row = {"method": name, "run": "", "aggregator": without.aggregator, "structural": None}
        for s, _ in TABLE_SUBSETS:
            for k in TABLE_K:
                row[f"{s}/R@{k}"] = with_.recall_at(s, k) - without.recall_at(s, k)
        for s, _ in TABLE_SUBSETS:
            row[f"{s}/queries"] = None
        rows.append(row)
    return rows


def _cell(v: float, delta: bool) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    return f"{v:+.1f}" if delta else f"{v:.1f}"


def results_table(runs: Sequence[RunResult]) -> str:
    """The paper's Table 3 as Markdown: one row per run, R@1/R@5/R@10 (percent, one decimal) for Whole,
    Easy (E), Hard (H) and Semi-Hard (SH), then the Δ rows (signed); ``–`` where a subset has no queries."""
    cols = [f"{short} R@{k}" for _, short in TABLE_SUBSETS for k in TABLE_K]
    lines = ["| Method | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for row in results_rows(runs):
        delta = row["structural"] is None
        cells = [_cell(row[f"{s}/R@{k}"], delta) for s, _ in TABLE_SUBSETS for k in TABLE_K]
        name = str(row["method"]).replace("|", "\\|")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def results_csv(runs: Sequence[RunResult]) -> str:
    """The rows of :func:`results_rows` as CSV: ``method, run, aggregator, structural``, then
    ``whole_R@1`` … ``semi_hard_R@10`` (percent, 4 decimals, ``nan`` without queries) and the query counts."""
    rows = results_rows(runs)
    keys = [f"{s}/R@{k}" for s, _ in TABLE_SUBSETS for k in TABLE_K]
    qkeys = [f"{s}/queries" for s, _ in TABLE_SUBSETS]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "run", "aggregator", "structural", *(k.replace("/", "_") for k in keys + qkeys)])
    for row in rows:
        st = "" if row["structural"] is None else str(row["structural"]).lower()
        w.writerow([row["method"], row["run"], row["aggregator"], st, *(f"{row[k]:.4f}" for k in keys),
                    *("" if row[k] is None else str(row[k]) for k in qkeys)])
    return buf.getvalue()


# --- pictures -------------------------------------------------------------------------------------------------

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


# --- Stage I --------------------------------------------------------------------------------------------------

@dataclass
class BEVExample:
    """One Stage I test sample: ``gt`` ``(C, H, W)`` uint8 in {0, 1} and ``pred`` ``(C, H, W)`` float32
    probabilities, channels ``classes`` (the Stage I model's classes)."""

    token: str
    gt: np.ndarray
    pred: np.ndarray
    classes: tuple[str, ...]


def find_stage1_run(path: str | Path) -> Path:
    """A Stage I run folder from ``runs/<name>/version_<n>/``, ``runs/<name>/`` (newest version with
    ``predictions/tokens.csv``) or a checkpoint ``<run>/checkpoints/<file>.ckpt`` inside one."""
    p = Path(path)
    if p.is_file() and p.suffix == ".ckpt":
        run = p.parent.parent
        if p.parent.name != "checkpoints" or not (run / "config.yaml").is_file():
            raise ReportError(f"--stage1 {p} is a checkpoint outside a run folder: give the Stage I run folder "
                              f"(runs/<name>/version_<n>/) whose predictions/ `bev2pr bev predict` wrote")
        return run
    if p.is_dir() and not (p / "config.yaml").is_file():
        versions = [d for d in _version_dirs(p) if (d / "config.yaml").is_file()]
        with_pred = [d for d in versions if (d / "predictions" / "tokens.csv").is_file()]
        if versions:
            return (with_pred or versions)[-1]
    if not p.is_dir() or not (p / "config.yaml").is_file():
        raise ReportError(f"--stage1 {p} is not a Stage I run folder (no config.yaml): give runs/<name>/version_<n>/ "
                          f"of `bev2pr bev fit`, runs/<name>/, or a checkpoint in its checkpoints/")
    return p


def load_bev_examples(stage1: str | Path, n: int = 4) -> list[BEVExample]:
    """The first ``n`` predictions of a Stage I run (``predictions/<token>.png`` of ``bev2pr bev predict``, in
    ``tokens.csv`` order) with their ground truth, drawn from the map through the run's
    :class:`~bev2pr.data.BEVPretrainDataModule` (its ``data:`` section of ``config.yaml``)."""
    from bev2pr.data.datamodules import BEVPretrainDataModule
    from bev2pr.data.errors import DatasetError

    run = find_stage1_run(stage1)
    cfg = read_config(run)
    model, data = _section(cfg, "model"), _section(cfg, "data")
    where = run / "config.yaml"
    if "aggregator" in model or ("classes" not in model and "dataroot" not in data):
        raise ReportError(f"--stage1 {run}: {where} is not the config of a Stage I run (`bev2pr bev fit`)")
    classes = tuple(model.get("classes") or CLASSES)
    bad = [c for c in classes if c not in CLASSES]
    if bad:
        raise ReportError(f"{where}: model.classes names {bad[0]!r}; valid: {', '.join(CLASSES)}")
    fix = (f"write them with: bev2pr bev predict --config {where} --ckpt_path {_checkpoint(run)} "
           f"--prediction_writer.output_dir {run / 'predictions'}")
    tok_path = run / "predictions" / "tokens.csv"
    if not tok_path.is_file():
        raise ReportError(f"Stage I run {run} has no BEV predictions ({tok_path} is missing); {fix}")
    tokens = _read_tokens(tok_path, fix)[:n]
    kwargs = {k: data[k] for k in ("version", "index", "transform", "raster") if data.get(k) is not None}
    for k in ("index_dir", "cache_dir"):
        if data.get(k):
            kwargs[k] = str(_resolve(str(data[k]), run, cfg))
    if not data.get("dataroot"):
        raise ReportError(f"{where} lacks data.dataroot (the dataroot whose map gives the ground truth)")
    try:
        dm = BEVPretrainDataModule(str(_resolve(str(data["dataroot"]), run, cfg)), num_workers=0, pin_memory=False,
                                   **kwargs)
        dm.setup("predict")
    except (DatasetError, TypeError) as err:
        raise ReportError(f"Stage I run {run}: {err}") from None
    row_of = {t: i for i, t in enumerate(dm.samples.token)}
    channels = [CLASSES.index(c) for c in classes]
    out = []
    for t in tokens:
        png = run / "predictions" / f"{t}.png"
        img = cv2.imread(str(png), cv2.IMREAD_COLOR)
        if img is None:
            raise ReportError(f"cannot read {png} (listed in {tok_path}); {fix}")
        if t not in row_of:
            raise ReportError(f"{tok_path} names sample {t} that the index of {where} lacks; {fix}")
        i = row_of[t]
        s = dm.samples
        gt = dm.val_set.gt(s.token[i], s.location[i], s.rotation[i], s.translation[i])
        pred = img[..., ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0  # R, G, B = the three classes
        if pred.shape[1:] != gt.shape[1:]:
            raise ReportError(f"{png} is {pred.shape[2]}×{pred.shape[1]} but the ground truth grid of {where} is "
                              f"{gt.shape[2]}×{gt.shape[1]}; {fix}")
        out.append(BEVExample(t, gt[channels], pred[channels], classes))
    return out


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


# --- the report -----------------------------------------------------------------------------------------------

def default_out(run: str | Path) -> Path:
    """The default report folder: ``report/`` beside the run's ``<name>/`` folder (``runs/report`` for
    ``runs/<name>/version_<n>``)."""
    return Path(run).parent.parent / "report"


def report_markdown(runs: Sequence[RunResult], bev_note: str | None = None) -> str:
    """The text of ``results.md``: the table, query counts, the runs and the pictures."""
    lines = ["# BEV²PR results", "",
             "Recall@k (%) on the test split — the numbers `bev2pr vpr test` logs — in the layout of the paper's "
             "Table 3: Whole, Easy (E), Hard (H), Semi-Hard (SH). Δ: with BEV minus without BEV.", "",
             results_table(runs), "", "Test queries:", ""]
    for r in runs:
        counts = ", ".join(f"{short} {r.queries(s)}" for s, short in TABLE_SUBSETS[1:])
        lines.append(f"- {r.name}: {r.queries()} ({counts}); run `{r.path}`, aggregator `{r.aggregator}`, "
                     f"structural `{str(r.structural).lower()}`")
    lines += ["", "![Recall@N](recall_at_n.png)", "", "![Retrieval examples](retrieval_examples.png)", ""]
    lines += [bev_note if bev_note else "![BEV predictions beside ground truth](bev_examples.png)", ""]
    return "\n".join(lines)


def write_report(runs: Sequence[RunResult], out: str | Path, stage1: str | Path | None = None,
                 overwrite: bool = False, n_queries: int = 4, n_bev: int = 4) -> Path:
    """Write the report folder ``out`` atomically: ``results.md``, ``results.csv``, ``recall_at_n.png``,
    ``retrieval_examples.png`` and, with a Stage I run ``stage1``, ``bev_examples.png`` (without it,
    ``results.md`` says it was skipped). ``out`` must be new or empty, or an earlier report with ``overwrite``.
    Returns ``out``."""
    if not runs:
        raise ReportError("give at least one Stage II run")
    examples = load_bev_examples(stage1, n_bev) if stage1 is not None else None
    note = None if examples is not None else ("BEV predictions: skipped — no Stage I run given "
                                              "(`bev2pr report … --stage1 runs/<stage I name>/version_<n>`).")
    with atomic_output_dir(out, "report", overwrite) as tmp:
        write_text_atomic(tmp / "results.md", report_markdown(runs, note))
        write_text_atomic(tmp / "results.csv", results_csv(runs))
        plot_recall_curves(runs, tmp / "recall_at_n.png")
        plot_retrievals(runs, tmp / "retrieval_examples.png", n_queries=n_queries)
        if examples is not None:
            plot_bev(examples, tmp / "bev_examples.png")
    return Path(out)


__all__ = ["BEVExample", "ReportError", "RunResult", "default_name", "default_out", "delta_pairs", "example_queries",
           "find_run", "find_stage1_run", "load_bev_examples", "load_run", "load_runs", "plot_bev",
           "plot_recall_curves", "plot_retrievals", "predict_command", "read_config", "recall_curves",
           "report_markdown", "results_csv", "results_rows", "results_table", "retrievals", "save_figure",
           "write_report"]
