"""Run loading of ``bev2pr report``: Stage II runs with their test-split recall, and Stage I examples.

:func:`load_run` reads a Stage II run folder (its ``config.yaml``, the VPR-NuScenes index it names and the
test-split descriptors of ``bev2pr vpr predict``) and computes recall@1..25 with :class:`bev2pr.eval.RecallAtK`;
:func:`load_bev_examples` reads the predicted maps of a Stage I run with their ground truth. Run folders are
found and read with :mod:`bev2pr.runs.layout` and :mod:`bev2pr.runs.predictions`.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bev2pr.aggregators.registry import aggregator_title
from bev2pr.errors import Bev2prError
from bev2pr.eval.references import l2_rows
from bev2pr.geometry import CLASSES
from bev2pr.protocol import CONDITIONS, DIFFICULTIES
from bev2pr.runs.layout import (
    PREDICTIONS_DIR,
    RunFolderError,
    config_section,
    find_run,
    find_stage1_run,
    predict_command,
    read_config,
    resolve_path,
)
from bev2pr.runs.predictions import DESCRIPTORS_FILE, TOKENS_FILE, read_bev_map, read_descriptors, read_tokens

if TYPE_CHECKING:
    from bev2pr.data.index import VPRIndex
    from bev2pr.eval.recall import Rankings

#: The ranks N of the recall curves (``recall@N`` for N = 1..25).
RECALL_N: tuple[int, ...] = tuple(range(1, 26))
#: Query subsets of the curves: all test queries, then each difficulty.
SUBSETS: tuple[str, ...] = ("whole", *DIFFICULTIES)


class ReportError(Bev2prError):
    """A run folder, config or prediction file that the report cannot use; the message says what would do."""


@dataclass
class RunResult:
    """One Stage II run, its test-split descriptors and their recall.

    Attributes:
        path: the run folder (``runs/<name>/version_<n>``), as given.
        name: the run's name in tables and legends: its row's, with what tells it from the row's other runs.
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
        seed: the config's ``seed_everything`` (``None`` if it has none).
        stage1: ``model.stage1_checkpoint`` as the config gives it (``None`` without one).
        streams: with the structural stream, the recall (as ``recall``) of each stream's descriptor alone:
            ``{"visual": …, "structural": …}``, the fused descriptor's first ``descriptor_dim − structural_dim``
            columns and its last ``structural_dim``, each L2-normalised (:func:`stream_descriptors`).
        row: the row (kind of run) it belongs to: the name given to :func:`load_run`, else :func:`row_name` of its
            config. Runs of one row are its seeds: tables give their mean ± std.
        share_bottom: ``model.share_bottom`` (the visual stream on Stage I's frozen bottom; else its own trunk).
        stream_rankings: the :class:`Rankings` behind ``streams``, by stream (which queries each finds).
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
    seed: int | None = None
    stage1: str | None = None
    streams: dict[str, dict[str, float]] = field(default_factory=dict)
    row: str = ""
    share_bottom: bool = True
    stream_rankings: dict[str, Rankings] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.row = self.row or self.name  # a run built without a row is a row of its own name

    def recall_at(self, subset: str, k: int, stream: str | None = None) -> float:
        """Recall@k in percent of ``subset`` (``whole``, ``easy``, ``semi_hard``, ``hard``) of the fused descriptor
        or, with ``stream`` (``visual``, ``structural``), of that stream alone; NaN without queries."""
        key = f"recall@{k}" if subset == "whole" else f"{subset}/recall@{k}"
        recall = self.recall if stream is None else self.streams[stream]
        if key not in recall:
            raise KeyError(f"no {key} in the recall of {self.path}: subsets {', '.join(SUBSETS)}, k 1..{RECALL_N[-1]}")
        return recall[key]

    def queries(self, subset: str = "whole") -> int:
        """Number of test queries of ``subset``."""
        return int(self.recall["queries" if subset == "whole" else f"{subset}/queries"])


# --- runs -----------------------------------------------------------------------------------------------------

def default_name(aggregator: str, structural: bool) -> str:
    """``"Conv-AP w/ BEV"``: the paper's aggregator name and the structural stream."""
    return f"{aggregator_title(aggregator)} {'w/' if structural else 'w/o'} BEV"


def class_titles(classes: Sequence[str]) -> str:
    """``"lane divider + lane boundary"``: the classes as words, in the order given."""
    return " + ".join(c.replace("_", " ").replace("ped ", "pedestrian ") for c in classes)


def row_name(aggregator: str, structural: bool, share_bottom: bool = True, visual_weights: str | None = None,
             stage1_classes: Sequence[str] | None = None) -> str:
    """The row of a run, from its model options: :func:`default_name`, then what sets it apart from the paper's
    default row: its own trunk (``share_bottom: false``; "two trunks" with the structural stream, paper Table 4
    ①, ③), started from random weights (``visual_weights: none``), and a Stage I trained on a subset of the
    classes (Table 5): ``"Conv-AP w/o BEV, own trunk (random init)"``, ``"Conv-AP w/ BEV, lane divider"``."""
    name = default_name(aggregator, structural)
    if not share_bottom:
        name += ", two trunks" if structural else ", own trunk"
        if visual_weights == "none":
            name += " (random init)"
    if structural and stage1_classes and set(stage1_classes) != set(CLASSES):
        name += f", {class_titles(stage1_classes)}"
    return name


def _stage1_classes(checkpoint: str | None, run: Path, cfg: dict) -> tuple[str, ...] | None:
    """The classes of the Stage I run whose checkpoint a Stage II config names (its ``config.yaml``'s
    ``model.classes``, default all three); ``None`` where the checkpoint lies outside a readable run folder."""
    if checkpoint is None:
        return None
    try:
        stage1 = find_stage1_run(resolve_path(checkpoint, run, cfg))
        classes = config_section(read_config(stage1), "model").get("classes")
    except Bev2prError:
        return None
    return tuple(classes) if isinstance(classes, (list, tuple)) and classes else CLASSES


def _load_index(run: Path, cfg: dict) -> VPRIndex:
    from bev2pr.data.errors import DatasetError
    from bev2pr.data.index import IndexConfig, VPRIndex, build_index
    from bev2pr.data.reading import read_front_camera

    data = config_section(cfg, "data")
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
            return VPRIndex.load(resolve_path(str(data["index_dir"]), run, cfg), expect=expect)
        if not data.get("dataroot"):
            raise ReportError(f"{where} names neither data.index_dir nor data.dataroot: the report needs the index "
                              f"of the run's data")
        root = resolve_path(str(data["dataroot"]), run, cfg)
        return build_index(read_front_camera(root, str(data.get("version") or "v1.0-trainval")),
                           expect or IndexConfig())
    except DatasetError as err:
        raise err.within(f"run {run} (the index of {where})") from None


def load_run(path: str | Path, name: str | None = None) -> RunResult:
    """Load one Stage II run and compute its test-split recall (k = 1..25), as ``bev2pr vpr test`` does.

    Args:
        path: ``runs/<name>/version_<n>/`` or ``runs/<name>/`` (see :func:`find_run`).
        name: its row's name (default :func:`row_name` of the config's aggregator, streams, bottom and Stage I).

    Raises:
        ReportError: not a run folder, a config without ``model.aggregator`` (e.g. a Stage I run), missing or
            malformed predictions (the message gives the ``bev2pr vpr predict`` command), predictions of another
            index, of another split or of part of the test split, NaN descriptors.
    """
    run = find_run(path)
    cfg = read_config(run)
    model, data = config_section(cfg, "model"), config_section(cfg, "data")
    where = run / "config.yaml"
    if "aggregator" not in model:
        stage1 = " — it looks like a Stage I run (`bev2pr bev`): give it as --stage1" if "classes" in model else ""
        raise ReportError(f"{where} is not the config of a Stage II run (`bev2pr vpr fit`): it lacks "
                          f"model.aggregator{stage1}")
    aggregator = str(model["aggregator"])
    structural = model.get("structural", True)  # BEV2PRModule's default
    if not isinstance(structural, bool):
        raise ReportError(f"{where}: model.structural must be true or false, got {structural!r}")
    pred = run / PREDICTIONS_DIR
    desc_path, tok_path = pred / DESCRIPTORS_FILE, pred / TOKENS_FILE
    fix = f"write them with: {predict_command(run)}"
    desc, tokens = read_descriptors(pred, fix)
    index = _load_index(run, cfg)
    dataroot = resolve_path(str(data.get("dataroot") or index.meta.get("dataroot") or "."), run, cfg)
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
    try:
        recall, rankings = split_recall(index, rows, desc)
    except ValueError as err:
        raise ReportError(f"{desc_path}: {err}") from None
    seed = cfg.get("seed_everything")
    stage1 = None if model.get("stage1_checkpoint") is None else str(model["stage1_checkpoint"])
    try:
        scored = {k: split_recall(index, rows, d) for k, d in stream_descriptors(desc, model).items()} \
            if structural else {}
    except ReportError as err:
        raise ReportError(f"{desc_path}: {err}; {fix}") from None
    share_bottom = model.get("share_bottom", True) is not False  # BEV2PRModule's default: true
    row = name or row_name(aggregator, structural, share_bottom, model.get("visual_weights"),
                           _stage1_classes(stage1, run, cfg) if structural else None)
    return RunResult(run, row, aggregator, structural, cfg, dataroot, index, rows, desc, recall, rankings,
                     seed if isinstance(seed, int) else None, stage1, {k: v[0] for k, v in scored.items()}, row,
                     share_bottom, {k: v[1] for k, v in scored.items()})


def stream_descriptors(fused: np.ndarray, model: dict) -> dict[str, np.ndarray]:
    """Each stream's descriptor of a two-stream run's fused ones ``(N, D)``: ``f = concat(w_v·f_v, w_s·f_s)`` (then
    L2-normalised) with unit ``f_v`` and ``f_s``, so its first ``D − structural_dim`` columns, L2-normalised, are
    ``f_v`` (up to its sign) and its last ``structural_dim`` are ``f_s``. ``model`` is the run config's ``model:``
    section (``bev2pr vpr fit`` writes every option there); ``{}`` where it gives no ``descriptor_dim`` and
    ``structural_dim``."""
    if model.get("descriptor_dim") is None or model.get("structural_dim") is None:
        return {}
    dim, structural_dim = int(model["descriptor_dim"]), int(model["structural_dim"])
    if fused.shape[1] != dim or not 0 < structural_dim < dim:
        raise ReportError(f"descriptors of {fused.shape[1]} columns, but the run's config gives descriptor_dim {dim} "
                          f"and structural_dim {structural_dim}")
    return {"visual": l2_rows(fused[:, :dim - structural_dim]), "structural": l2_rows(fused[:, dim - structural_dim:])}


def split_recall(index: VPRIndex, rows: np.ndarray, descriptors: np.ndarray) -> tuple[dict[str, float], Rankings]:
    """Recall@1..25 in percent (:meth:`RecallAtK.compute`, as floats) and its rankings of ``descriptors``
    ``(N, D)``, row ``i`` describing index row ``rows[i]`` (the whole test split).

    Raises:
        ValueError: NaN descriptors, rows outside the index.
    """
    import torch

    from bev2pr.eval.recall import RecallAtK, RetrievalGroundTruth

    metric = RecallAtK(RetrievalGroundTruth.from_index(index), k=RECALL_N)
    metric.update(torch.from_numpy(np.asarray(descriptors, np.float32)), torch.from_numpy(rows))
    return {k: float(v) for k, v in metric.compute().items()}, metric.rankings()


def load_runs(paths: Sequence[str | Path], names: Sequence[str] | None = None) -> list[RunResult]:
    """:func:`load_run` of each path; ``names`` gives the row names (one per path; runs of one name form one row,
    its seeds). The runs of a row get what tells them apart appended to their name: their seed (``Conv-AP w/ BEV,
    seed 41``), with several Stage I models that too, else their run folder (``Conv-AP w/ BEV
    (vpr_convap_bev/version_1)``)."""
    paths = list(paths)
    if not paths:
        raise ReportError("give at least one Stage II run folder")
    if names is not None and len(names) != len(paths):
        raise ReportError(f"--names gives {len(names)} name(s) for {len(paths)} run(s); give one name per RUN, in "
                          f"the same order")
    runs = [load_run(p, None if names is None else names[i]) for i, p in enumerate(paths)]
    for row in dict.fromkeys(r.row for r in runs):
        same = [r for r in runs if r.row == row]
        if len(same) < 2:
            continue
        keys = [(r.stage1, r.seed) for r in same]
        if len(set(keys)) < len(same) or any(r.seed is None for r in same):
            for r in same:
                r.name = f"{r.row} ({r.path.parent.name}/{r.path.name})"
            continue
        several = len({r.stage1 for r in same}) > 1
        for r in same:
            r.name = f"{r.row}, {run_label(r, several)}"
    return runs


def run_label(run: RunResult, several_stage1: bool = False) -> str:
    """What tells a run from others of its kind: ``seed 21``, with several Stage I models ``Stage I
    bev_synthetic/version_11, seed 21``; without a seed, its folder (``vpr_convap/version_2``)."""
    stage1 = f"Stage I {stage1_label(run.stage1)}, " if several_stage1 else ""
    return stage1 + (f"seed {run.seed}" if run.seed is not None else f"{run.path.parent.name}/{run.path.name}")


def stage1_label(checkpoint: str | None) -> str:
    """A short name of a Stage I checkpoint: ``<name>/<version>`` of its run folder
    (``runs/bev_synthetic/version_11/checkpoints/last.ckpt`` → ``bev_synthetic/version_11``), else its file name."""
    if checkpoint is None:
        return "none"
    p = Path(checkpoint)
    if p.parent.name == "checkpoints" and len(p.parents) > 2:
        return f"{p.parents[2].name}/{p.parents[1].name}"
    return p.name


# --- numbers --------------------------------------------------------------------------------------------------

def recall_curves(run: RunResult, n: Sequence[int] = RECALL_N) -> dict[str, np.ndarray]:
    """Recall@N in percent for every ``N`` in ``n`` (default 1..25): ``{subset: (len(n),) float64}`` for
    ``whole``, ``easy``, ``semi_hard``, ``hard`` (NaN where a subset has no queries)."""
    return {s: np.array([run.recall_at(s, k) for k in n], dtype=np.float64) for s in SUBSETS}


# --- Stage I --------------------------------------------------------------------------------------------------

@dataclass
class BEVExample:
    """One Stage I test sample: ``gt`` ``(C, H, W)`` uint8 in {0, 1} and ``pred`` ``(C, H, W)`` float32
    probabilities, channels ``classes`` (the Stage I model's classes), with its scene and condition."""

    token: str
    gt: np.ndarray
    pred: np.ndarray
    classes: tuple[str, ...]
    scene: str = ""
    condition: str = ""

    def iou(self, threshold: float = 0.5) -> dict[str, float]:
        """Each class's IoU of the prediction (cells ``≥ threshold``) with the ground truth, |P ∩ G| / |P ∪ G|;
        NaN where both are empty."""
        pred, gt = self.pred >= threshold, self.gt > 0
        inter, union = (pred & gt).sum(axis=(1, 2)), (pred | gt).sum(axis=(1, 2))
        return {c: float(i / u) if u else float("nan") for c, i, u in zip(self.classes, inter, union)}


@dataclass
class Stage1Run:
    """A Stage I run folder read for the report: its config, classes and the
    :class:`~bev2pr.data.BEVPretrainDataModule` of its ``data:`` section (set up for predict), whose rasters are
    the ground truth."""

    path: Path
    config: dict
    classes: tuple[str, ...]
    datamodule: object
    row_of: dict[str, int] = field(default_factory=dict)  # sample token → row of the datamodule's samples

    @property
    def predictions(self) -> Path:
        """The run's ``predictions/`` folder (``bev2pr bev predict``: ``tokens.csv`` and a PNG map per sample)."""
        return self.path / PREDICTIONS_DIR

    def fix(self) -> str:
        """What writes the run's predictions (for error messages)."""
        return f"write them with: {predict_command(self.path, 'bev')}"

    def ground_truth(self, token: str) -> np.ndarray:
        """``(C, H, W)`` uint8 raster of sample ``token`` in the BEV grid, channels :attr:`classes`; KeyError for a
        token outside the run's index."""
        dm = self.datamodule
        s = dm.samples
        i = self.row_of[token]
        gt = dm.val_set.gt(s.token[i], s.location[i], s.rotation[i], s.translation[i])
        return gt[[CLASSES.index(c) for c in self.classes]]

    def has(self, token: str) -> bool:
        """Whether sample ``token`` is in the run's index (so :meth:`ground_truth` can draw it)."""
        return token in self.row_of


def load_stage1(stage1: str | Path) -> Stage1Run:
    """Read a Stage I run (``runs/<name>/version_<n>/``, ``runs/<name>/`` or a checkpoint inside one).

    Raises:
        ReportError: not a Stage I run, unknown classes, no ``data.dataroot``, data that cannot be read.
    """
    from bev2pr.data.datamodules import BEVPretrainDataModule
    from bev2pr.data.errors import DatasetError

    try:
        run = find_stage1_run(stage1)
    except RunFolderError as err:
        raise err.within("--stage1") from None
    cfg = read_config(run)
    model, data = config_section(cfg, "model"), config_section(cfg, "data")
    where = run / "config.yaml"
    if "aggregator" in model or ("classes" not in model and "dataroot" not in data):
        raise ReportError(f"--stage1 {run}: {where} is not the config of a Stage I run (`bev2pr bev fit`)")
    classes = tuple(model.get("classes") or CLASSES)
    bad = [c for c in classes if c not in CLASSES]
    if bad:
        raise ReportError(f"{where}: model.classes names {bad[0]!r}; valid: {', '.join(CLASSES)}")
    kwargs = {k: data[k] for k in ("version", "index", "transform", "raster", "val_fraction")
              if data.get(k) is not None}
    for k in ("index_dir", "cache_dir"):
        if data.get(k):
            kwargs[k] = str(resolve_path(str(data[k]), run, cfg))
    if not data.get("dataroot"):
        raise ReportError(f"{where} lacks data.dataroot (the dataroot whose map gives the ground truth)")
    try:
        dm = BEVPretrainDataModule(str(resolve_path(str(data["dataroot"]), run, cfg)), num_workers=0, pin_memory=False,
                                   **kwargs)
        dm.setup("predict")
    except DatasetError as err:
        raise err.within(f"Stage I run {run}") from None
    except TypeError as err:
        raise ReportError(f"Stage I run {run}: {err}") from None
    return Stage1Run(run, cfg, classes, dm, {t: i for i, t in enumerate(dm.samples.token)})


def load_bev_examples(stage1: str | Path | Stage1Run, n: int = 4) -> list[BEVExample]:
    """``n`` predictions of a Stage I run (``predictions/<token>.png`` of ``bev2pr bev predict``) with their ground
    truth, drawn from the map through the run's :class:`~bev2pr.data.BEVPretrainDataModule` (its ``data:``
    section of ``config.yaml``): the first of each condition (Day, Night, Day&Rain, Night&Rain) in ``tokens.csv``
    order, then the next ones in that order."""
    run = stage1 if isinstance(stage1, Stage1Run) else load_stage1(stage1)
    fix = run.fix()
    tokens = read_tokens(run.predictions, fix)
    for t in tokens:
        if not run.has(t):
            raise ReportError(f"{run.predictions / TOKENS_FILE} names sample {t} that the index of "
                              f"{run.path / 'config.yaml'} lacks; {fix}")
    index = run.datamodule.index
    condition = {t: str(index["condition"][run.row_of[t]]) for t in tokens}
    first = [next((t for t in tokens if condition[t] == c), None) for c in CONDITIONS]
    chosen = list(dict.fromkeys([t for t in first if t is not None] + list(tokens)))[:n]
    channels = [CLASSES.index(c) for c in run.classes]
    out = []
    for t in chosen:
        pred = read_bev_map(run.predictions, t, fix)
        gt = run.ground_truth(t)
        if pred.shape[1:] != gt.shape[1:]:
            raise ReportError(f"{run.predictions / t}.png is {pred.shape[2]}×{pred.shape[1]} but the ground truth "
                              f"grid of {run.path / 'config.yaml'} is {gt.shape[2]}×{gt.shape[1]}; {fix}")
        out.append(BEVExample(t, gt, pred[channels], run.classes, str(index["scene_name"][run.row_of[t]]),
                              condition[t]))
    return out


__all__ = ["RECALL_N", "SUBSETS", "BEVExample", "ReportError", "RunResult", "Stage1Run", "class_titles", "default_name",
           "load_bev_examples", "load_run", "load_runs", "load_stage1", "recall_curves", "row_name", "run_label",
           "split_recall", "stage1_label", "stream_descriptors"]
