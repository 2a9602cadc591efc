"""Rendering many images at once: forked worker processes that share the town's raster, with a progress bar."""
from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
from pathlib import Path

import cv2

from bev2pr.errors import Bev2prError
from bev2pr.synth.config import _is_int
from bev2pr.synth.render import Renderer
from bev2pr.utils.io import write_image_atomic
from bev2pr.utils.progress import progress_bar, stage_line

JPEG_QUALITY = 90
MAX_WORKERS = 256


# Worker state (set before forking so that the town raster is shared copy-on-write).
_RENDERER: Renderer | None = None


def _render_job(job: tuple) -> None:
    path, cam, condition, seed, heading = job
    assert _RENDERER is not None
    rgb = _RENDERER.render(cam, condition, seed=seed, heading=heading)
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if path.endswith(".jpg") else []
    write_image_atomic(Path(path), rgb[..., ::-1], params, strict=True)


def _worker_init() -> None:
    # The parent handles Ctrl-C and SIGTERM (and then terminates the pool); workers just stop, and die
    # with the parent should it be killed outright (Linux), instead of writing into a removed folder.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def check_workers(workers: int | None) -> None:
    """Raise unless ``workers`` is a number of render processes (1 to :data:`MAX_WORKERS`) or ``None``."""
    if workers is not None and (not _is_int(workers) or not 1 <= workers <= MAX_WORKERS):
        raise Bev2prError(f"workers must be an integer from 1 to {MAX_WORKERS} (or None for all cores), "
                          f"got {workers!r}")


def render_jobs(renderer: Renderer, jobs: list[tuple], workers: int | None, progress: bool) -> None:
    """Render and write every job ``(path, camera, condition, seed, heading)`` (JPEG or PNG by the path's suffix)
    in ``workers`` forked processes (``None``: the cores, at most 8), with a progress bar."""
    global _RENDERER
    _RENDERER = renderer
    n_workers = max(1, min(workers if workers is not None else min(os.cpu_count() or 1, 8), len(jobs)))
    if progress:
        W, H = (jobs[0][1].width, jobs[0][1].height) if jobs else (0, 0)
        stage_line(f"bev2pr synth: rendering {len(jobs)} images ({W}x{H}) in {n_workers} process(es)")
    bar = progress_bar(total=len(jobs), desc="bev2pr synth: rendering", unit="img", disable=not progress)
    try:
        if n_workers > 1 and "fork" in mp.get_all_start_methods():
            with mp.get_context("fork").Pool(n_workers, initializer=_worker_init) as pool:
                for _ in pool.imap_unordered(_render_job, jobs, chunksize=4):
                    bar.update()
        else:
            for job in jobs:
                _render_job(job)
                bar.update()
    finally:
        bar.close()
        _RENDERER = None
