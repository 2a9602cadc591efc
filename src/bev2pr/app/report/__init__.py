"""``bev2pr report``: the paper's Table 3, recall@N curves and retrieval pictures from Stage II run folders.

The report library of the app wing (like :mod:`bev2pr.app.cli`): it reads run folders of the LightningCLI, the
VPR-NuScenes index, the test-split descriptors that ``bev2pr vpr predict --data.predict_split test``
writes, and computes recall with :class:`bev2pr.eval.RecallAtK` — the numbers ``bev2pr vpr test`` logs.
:mod:`bev2pr.report` re-exports it and stays its stable import path. Its modules, each importing only
those before it: :mod:`~bev2pr.app.report.runs` (loading runs and their recall, Stage I runs and examples),
:mod:`~bev2pr.app.report.references` (the training-free references: thumbnail, map pooling, ceiling),
:mod:`~bev2pr.app.report.tables` (Table 3, the mean ± std summary, CSV,
claims), :mod:`~bev2pr.app.report.figures` (the pictures) and
:mod:`~bev2pr.app.report.writing` (the report folder).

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
    plot_retrievals(runs, "retrieval_examples.png")  # returns the RGB picture

The recall curves are drawn on matplotlib's Agg canvas without pyplot (no global backend is changed), the
photo grids with OpenCV, and every file is written atomically (temporary sibling + rename);
:func:`write_report` writes the whole report folder as one atomic output (see
:func:`bev2pr.utils.io.atomic_output_dir`).
"""
from bev2pr.app.report.figures import (
    ExampleChoice,
    choice_lines,
    choose_examples,
    plot_bev,
    plot_recall_curves,
    plot_retrievals,
    retrievals,
    save_figure,
)
from bev2pr.app.report.references import Reference, imagenet_gem_descriptors, load_references
from bev2pr.app.report.runs import (
    RECALL_N,
    SUBSETS,
    BEVExample,
    ReportError,
    RunResult,
    Stage1Run,
    default_name,
    load_bev_examples,
    load_run,
    load_runs,
    load_stage1,
    recall_curves,
    row_name,
)
from bev2pr.app.report.tables import (
    Claim,
    claim_lines,
    delta_pairs,
    results_csv,
    results_rows,
    results_table,
    stream_overlap_table,
    summary_table,
)
from bev2pr.app.report.writing import default_out, report_markdown, write_report
from bev2pr.runs.layout import find_run, find_stage1_run, predict_command, read_config

__all__ = ["RECALL_N", "SUBSETS", "BEVExample", "Claim", "ExampleChoice", "Reference", "ReportError", "RunResult",
           "Stage1Run", "choice_lines", "choose_examples", "claim_lines", "default_name", "default_out", "delta_pairs",
           "find_run", "find_stage1_run", "imagenet_gem_descriptors", "load_bev_examples", "load_references",
           "load_run", "load_runs", "load_stage1", "plot_bev", "plot_recall_curves", "plot_retrievals",
           "predict_command", "read_config", "recall_curves", "report_markdown", "row_name", "results_csv",
           "results_rows", "results_table", "retrievals", "save_figure", "stream_overlap_table", "summary_table",
           "write_report"]
