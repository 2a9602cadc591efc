"""The report folder of ``bev2pr report``: ``results.md`` and what it shows, written as one atomic output."""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from bev2pr.app.report.figures import choice_lines, choose_examples, plot_bev, plot_recall_curves, plot_retrievals
from bev2pr.app.report.references import Reference, load_references
from bev2pr.app.report.runs import ReportError, RunResult, Stage1Run, load_bev_examples, load_stage1
from bev2pr.app.report.tables import (
    TABLE_SUBSETS,
    Claim,
    claim_lines,
    group_runs,
    results_csv,
    results_table,
    stream_overlap_table,
    summary_table,
)
from bev2pr.runs.layout import RunFolderError, run_summary
from bev2pr.utils.io import atomic_output_dir, write_text_atomic


def default_out(run: str | Path) -> Path:
    """The default report folder: ``report/`` beside the run's ``<name>/`` folder (``runs/report`` for
    ``runs/<name>/version_<n>``)."""
    return Path(run).parent.parent / "report"


def timing(info: dict) -> str:
    """``in M minutes, S s a step on T torch threads`` of a :func:`~bev2pr.runs.layout.run_summary` (the threads
    as ``machine.json`` records them, "(threads not recorded)" without it); ``""`` without the minutes."""
    if not math.isfinite(info["minutes"]):
        return ""
    threads = info.get("torch_threads")
    on = f"on {threads} torch thread{'s' if threads != 1 else ''}" if threads else "(threads not recorded)"
    return f"in {info['minutes']:.1f} minutes, {info['seconds_per_step']:.2f} s a step {on}"


def stage1_lines(stage1: Sequence[Stage1Run]) -> list[str]:
    """One line per Stage I run: its monitored score, epochs, steps, minutes and seconds a step and the torch
    threads it ran on (:func:`bev2pr.runs.layout.run_summary`)."""
    out = []
    for s in stage1:
        try:
            info = run_summary(s.path)
        except RunFolderError as err:
            out.append(f"Stage I {s.path}: {err}")
            continue
        score = f"best {info['monitor']} {info['score']:.3f}, " if info["score"] is not None else ""
        when = timing(info)
        when = f" {when} (validation included; scale the demo's minutes by it on another machine)" if when else ""
        out.append(f"Stage I {s.path.parent.name}/{s.path.name}: {score}{info['epochs']} epochs, {info['steps']} "
                   f"training steps{when}")
    return out


def fit_phrase(run: Path) -> str:
    """``; fit: E epochs, N steps in M minutes, S s a step on T torch threads`` of a Stage II run folder, ``""``
    for one without a finished fit."""
    try:
        info = run_summary(run)
    except RunFolderError:
        return ""
    when = timing(info)
    return f"; fit: {info['epochs']} epochs, {info['steps']} steps" + (f" {when}" if when else "")


def report_markdown(runs: Sequence[RunResult], bev_note: str | None = None,
                    references: Sequence[Reference] = (), stage1: Sequence[Stage1Run] = (),
                    claims: Sequence[Claim] = (), notes: Sequence[str] = (), examples: Sequence[str] = ()) -> str:
    """The text of ``results.md``: with several runs of a kind or references, the summary (mean ± std, Δ, the
    training-free references, each pair's Δ, the claims' verdicts, the Stage I runs), then the table of every run,
    query counts, the runs and the pictures, with ``examples`` (:func:`~bev2pr.app.report.figures.choice_lines`:
    what the retrieval examples show) above theirs."""
    lines = ["# BEV²PR results", ""]
    if references or any(len(g) > 1 for _, g in group_runs(runs)):
        lines += ["Each run and the mean ± std of its kind (population std), each pair's Δ (w/ BEV − w/o BEV, the same "
                  "Stage I and seed) and their mean, and training-free references on the same test split:", "",
                  summary_table(runs, references), ""]
        lines += [f"- {x}" for x in [*claim_lines(runs, claims), *stage1_lines(stage1), *notes]]
        lines += ["", "Every run:", ""]
    lines += ["Recall@k (%) on the test split — the numbers `bev2pr vpr test` logs — in the layout of the paper's "
              "Table 3: Whole, Easy (E), Hard (H), Semi-Hard (SH). Δ: with BEV minus without BEV.", "",
              results_table(runs), "", "Test queries:", ""]
    for r in runs:
        counts = ", ".join(f"{short} {r.queries(s)}" for s, short in TABLE_SUBSETS[1:])
        lines.append(f"- {r.name}: {r.queries()} ({counts}); run `{r.path}`, aggregator `{r.aggregator}`, "
                     f"structural `{str(r.structural).lower()}`{fit_phrase(r.path)}")
    overlap = stream_overlap_table(runs)
    if overlap:
        lines += ["", "Which stream finds what: test queries found at R@1 by the fused descriptor / its visual stream "
                  "alone / its structural stream alone / both streams / either stream (an oracle that picks the "
                  "better stream for each query), of the queries of each difficulty:", "", overlap]
    lines += ["", "![Recall@N](recall_at_n.png)", "", *examples, "" if examples else None,
              "![Retrieval examples](retrieval_examples.png)", ""]
    lines = [x for x in lines if x is not None]
    lines += [bev_note if bev_note else "![BEV predictions beside ground truth](bev_examples.png)", ""]
    return "\n".join(lines)


def write_report(runs: Sequence[RunResult], out: str | Path, stage1: str | Path | Sequence[str | Path] | None = None,
                 overwrite: bool = False, n_queries: int = 2, n_bev: int = 4, references: bool = True,
                 claims: Sequence[Claim] = ()) -> Path:
    """Write the report folder ``out`` atomically: ``results.md``, ``results.csv``, ``recall_at_n.png``,
    ``retrieval_examples.png`` (up to ``n_queries`` queries of each kind, :func:`~bev2pr.app.report.figures.
    choose_examples`) and, with Stage I runs ``stage1`` (one, or several), ``bev_examples.png`` of the
    first (without one, ``results.md`` says it was skipped). With ``references``, ``results.md`` also gives the
    training-free references (:func:`~bev2pr.app.report.references.load_references`: the thumbnail; with
    Stage I runs, each one's map pooling, which needs its predictions of the whole test split, and the ceiling)
    and, for ``claims``, a verdict each. ``out`` must be new or empty, or an earlier report with ``overwrite``.
    Returns ``out``."""
    if not runs:
        raise ReportError("give at least one Stage II run")
    paths = [] if stage1 is None else [stage1] if isinstance(stage1, (str, Path)) else list(stage1)
    stage1_runs = [load_stage1(p) for p in paths]
    examples = load_bev_examples(stage1_runs[0], n_bev) if stage1_runs else None
    note = None if examples is not None else ("BEV predictions: skipped — no Stage I run given "
                                              "(`bev2pr report … --stage1 runs/<stage I name>/version_<n>`).")
    refs, left_out = load_references(runs[0], stage1_runs) if references else ([], [])
    with atomic_output_dir(out, "report", overwrite) as tmp:
        choice = choose_examples(runs, n_queries)
        write_text_atomic(tmp / "results.md", report_markdown(runs, note, refs, stage1_runs, claims, left_out,
                                                              choice_lines(choice)))
        write_text_atomic(tmp / "results.csv", results_csv(runs))
        plot_recall_curves(runs, tmp / "recall_at_n.png")
        plot_retrievals(runs, tmp / "retrieval_examples.png", n_queries=n_queries, choice=choice)
        if examples is not None:
            plot_bev(examples, tmp / "bev_examples.png")
    return Path(out)


__all__ = ["default_out", "report_markdown", "stage1_lines", "write_report"]
