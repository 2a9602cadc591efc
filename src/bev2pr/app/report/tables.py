"""Tables of ``bev2pr report``: the paper's Table 3 (Markdown) and its rows as dicts and CSV, Δ rows included."""
from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bev2pr.aggregators.registry import aggregator_title
from bev2pr.app.report.references import CEILING, Reference
from bev2pr.app.report.runs import SUBSETS, ReportError, RunResult, run_label
from bev2pr.eval.streams import stream_overlap

#: Column groups of the paper's Table 3, in its order, with their short names.
TABLE_SUBSETS: tuple[tuple[str, str], ...] = (("whole", "Whole"), ("easy", "E"), ("hard", "H"), ("semi_hard", "SH"))
#: The ranks of the table.
TABLE_K: tuple[int, ...] = (1, 5, 10)


def _pair_groups(runs: Sequence[RunResult]) -> dict[str, list[tuple[RunResult, RunResult]]]:
    """The pairs of :func:`delta_pairs` by their title (``Δ Conv-AP (w/ − w/o BEV)``; ``Δ Conv-AP, own trunks
    (w/ − w/o BEV)`` for runs whose visual stream has its own trunk, Table 4's ③ beside ①), in run order."""
    out: dict[str, list[tuple[RunResult, RunResult]]] = {}
    for agg, shared in dict.fromkeys((r.aggregator, r.share_bottom) for r in runs):
        kind = [r for r in runs if (r.aggregator, r.share_bottom) == (agg, shared)]
        without = [r for r in kind if not r.structural]
        with_ = [r for r in kind if r.structural]
        title = f"Δ {aggregator_title(agg)}{'' if shared else ', own trunks'} (w/ − w/o BEV)"
        if len(without) == 1 and len(with_) == 1:
            out[title] = [(without[0], with_[0])]
            continue
        for r in with_:
            match = [w for w in without if (w.stage1, w.seed) == (r.stage1, r.seed)]
            if len(match) == 1 and r.seed is not None:
                out.setdefault(title, []).append((match[0], r))
    return out


def delta_pairs(runs: Sequence[RunResult]) -> list[tuple[str, RunResult, RunResult]]:
    """``(name, without-BEV run, with-BEV run)``: the runs of one aggregator and one bottom (Stage I's shared one,
    or each stream its own trunk), their one pair if they have exactly one run of each kind, else each with-BEV
    run beside the without-BEV run of the same Stage I checkpoint and seed (runs without such a partner get no
    Δ)."""
    out = []
    for title, pairs in _pair_groups(runs).items():
        several = len({b.stage1 for _, b in pairs}) > 1
        for a, b in pairs:
            out.append((title if len(pairs) == 1 else title.replace(" (w/", f", {run_label(b, several)} (w/"), a, b))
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


#: Columns of :func:`summary_table`: (subset, k, header).
SUMMARY_COLUMNS: tuple[tuple[str, int, str], ...] = (
    ("whole", 1, "Whole R@1"), ("whole", 5, "Whole R@5"), ("whole", 10, "Whole R@10"), ("easy", 1, "E R@1"),
    ("semi_hard", 1, "SH R@1"), ("hard", 1, "H R@1"), ("hard", 5, "H R@5"))


def _mean_std(values: Sequence[float], delta: bool = False) -> str:
    v = np.asarray(values, dtype=np.float64)
    if not np.isfinite(v).any():
        return "–"
    m = float(np.nanmean(v))
    text = f"{m:+.1f}" if delta else f"{m:.1f}"
    return text + (f" ± {float(np.nanstd(v)):.1f}" if len(v) > 1 else "")


def group_runs(runs: Sequence[RunResult]) -> list[tuple[str, list[RunResult]]]:
    """The runs by row (:attr:`RunResult.row`), in the order they come: ``(row name, runs)``."""
    groups: dict[str, list[RunResult]] = {}
    for r in runs:
        groups.setdefault(r.row, []).append(r)
    return list(groups.items())


def summary_table(runs: Sequence[RunResult], references: Sequence[Reference] = ()) -> str:
    """Markdown: the floor and the poolings (training-free references) first; then each group of runs
    (:func:`group_runs`), one row per run and, for several, their mean ± std (population std), and for runs with the
    structural stream each stream alone (mean ± std, :attr:`RunResult.streams`); then the Δ of each
    aggregator's pairs (:func:`delta_pairs`) alike, one row per pair and their mean ± std; the ceiling last."""
    cols = [h for *_, h in SUMMARY_COLUMNS]
    lines = ["| Descriptor | runs | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]

    def line(name: str, n: int | str, cells: list[str]) -> None:
        lines.append(f"| {name.replace('|', chr(92) + '|')} | {n} | " + " | ".join(cells) + " |")

    def rows(name: str, values: list[dict[tuple[str, int], float]], labels: list[str], delta: bool) -> None:
        if len(values) > 1:
            for label, v in zip(labels, values):
                line(label, 1, [_cell(v[s, k], delta) for s, k, _ in SUMMARY_COLUMNS])
        line(f"{name}, mean ± std" if len(values) > 1 else labels[0], len(values),
             [_mean_std([v[s, k] for v in values], delta) for s, k, _ in SUMMARY_COLUMNS])

    keys = [(s, k) for s, k, _ in SUMMARY_COLUMNS]
    below = [ref for ref in references if ref.name == CEILING]
    for ref in references:
        if ref not in below:
            line(ref.name, "–", [_cell(ref.recall_at(s, k), False) for s, k in keys])
    for name, group in group_runs(runs):
        rows(name, [{(s, k): r.recall_at(s, k) for s, k in keys} for r in group], [r.name for r in group], False)
        for stream in ("visual", "structural") if all(r.streams for r in group) else ():
            values = [[r.recall_at(s, k, stream) for r in group] for s, k in keys]
            line(f"{name}: its {stream} stream alone" + (", mean ± std" if len(group) > 1 else ""), len(group),
                 [_mean_std(v) for v in values])
    for title, mine in _pair_groups(runs).items():
        several = len({b.stage1 for _, b in mine}) > 1
        short = title.removesuffix(" (w/ − w/o BEV)")
        rows(title, [{(s, k): b.recall_at(s, k) - a.recall_at(s, k) for s, k in keys} for a, b in mine],
             [f"{short}, {run_label(b, several)}" if len(mine) > 1 else title for a, b in mine], True)
    for ref in below:
        line(ref.name, "–", [_cell(ref.recall_at(s, k), False) for s, k in keys])
    return "\n".join(lines)


@dataclass(frozen=True)
class Claim:
    """A claimed Δ (w/ − w/o BEV) of ``subset`` R@``k``: ``mean`` ± ``std`` percentage points."""

    subset: str
    k: int
    mean: float
    std: float

    @classmethod
    def parse(cls, text: str) -> Claim:
        """``hard@1=23.5:6.0`` → hard R@1 Δ +23.5 ± 6.0 (subsets: whole, easy, semi_hard, hard)."""
        m = re.fullmatch(r"(\w+)@(\d+)=([-+]?[\d.]+):([\d.]+)", text.strip())
        if not m or m.group(1) not in SUBSETS:
            raise ReportError(f"--claim {text!r}: write SUBSET@K=MEAN:STD, e.g. hard@1=23.5:6.0, with SUBSET one of "
                              f"{', '.join(SUBSETS)}")
        return cls(m.group(1), int(m.group(2)), float(m.group(3)), float(m.group(4)))


def claim_lines(runs: Sequence[RunResult], claims: Sequence[Claim]) -> list[str]:
    """One verdict line per claim: the measured Δ, mean ± std over every pair of :func:`delta_pairs`, and whether
    its mean lies within the claim's std of the claimed mean."""
    pairs = delta_pairs(runs)
    out = []
    for c in claims:
        d = np.array([b.recall_at(c.subset, c.k) - a.recall_at(c.subset, c.k) for _, a, b in pairs])
        if not len(d):
            out.append(f"verdict, Δ {c.subset} R@{c.k}: no pair of runs without and with BEV to measure it")
            continue
        m, sd = float(d.mean()), float(d.std())
        ok = abs(m - c.mean) <= c.std
        out.append(f"verdict, Δ {c.subset} R@{c.k}: measured {m:+.1f} ± {sd:.1f} over {len(d)} runs against the "
                   f"claimed {c.mean:+.1f} ± {c.std:.1f}: {'within' if ok else 'NOT within'} the claim's std")
    return out


def stream_overlap_table(runs: Sequence[RunResult], k: int = 1) -> str:
    """Which stream finds what, per two-stream run (:func:`bev2pr.eval.stream_overlap` at ``k``): for Whole, E, SH
    and H, the queries found by the fused descriptor / its visual stream alone / its structural stream alone / both
    streams / either (the oracle), of how many; ``""`` without a two-stream run."""
    runs = [r for r in runs if r.rankings is not None and set(r.stream_rankings) == {"visual", "structural"}]
    if not runs:
        return ""
    subsets = (("whole", "Whole"), ("easy", "E"), ("semi_hard", "SH"), ("hard", "H"))
    lines = ["| Run | " + " | ".join(short for _, short in subsets) + " |", "|---|" + "---:|" * len(subsets)]
    for r in runs:
        counts = stream_overlap(r.rankings, r.stream_rankings["visual"], r.stream_rankings["structural"], k)
        cells = [f"{c['fused']} / {c['visual']} / {c['structural']} / {c['both']} / {c['either']} of {c['queries']}"
                 for c in (counts[s] for s, _ in subsets)]
        lines.append(f"| {r.name.replace('|', chr(92) + '|')} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


__all__ = ["SUMMARY_COLUMNS", "TABLE_K", "TABLE_SUBSETS", "Claim", "claim_lines", "delta_pairs", "group_runs",
           "results_csv", "results_rows", "results_table", "stream_overlap_table", "summary_table"]
