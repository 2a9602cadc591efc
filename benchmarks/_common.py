"""What the benchmarks share: the offline model hub, the timer, the MACs counter, the synthetic camera batch, the
fresh-process memory probe and the command-line options that several scripts take.

Every script imports this module before bev2pr, timm or anything that imports huggingface_hub: importing it sets
``HF_HUB_OFFLINE=1`` (unless already set), so no benchmark reaches for a model hub. Scripts run as
``python benchmarks/NAME.py``, which puts this folder on ``sys.path``; so does the fresh process a script starts on
itself (:func:`fresh_process_peak_memory`).

Nothing here imports torch (or bev2pr) at import time: ``index.py``, ``synth.py`` and ``place_db.py`` never load
torch, and ``place_db.py`` reports its own resident memory.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

# Before anything imports huggingface_hub (timm does): it reads HF_HUB_OFFLINE once, at its import.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
if "huggingface_hub" in sys.modules:
    warnings.warn("huggingface_hub was imported before benchmarks/_common.py: HF_HUB_OFFLINE may not apply",
                  RuntimeWarning, stacklevel=2)

T = TypeVar("T")


# --- timing --------------------------------------------------------------------------------------------------------

def is_cuda(device: Any) -> bool:
    """Whether ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, a ``torch.device``) is a CUDA device."""
    return str(device).split(":")[0] == "cuda"


def timed(fn: Callable[[], Any], device: Any = "cpu", warmup: int = 1, repeats: int = 5) -> float:
    """Seconds per call of ``fn``: ``warmup`` calls first, then the mean over ``repeats`` calls
    (``time.perf_counter``). On a CUDA device the queue is drained before the clock starts and before it stops."""
    cuda = is_cuda(device)
    if cuda:
        import torch
    for _ in range(warmup):
        fn()
    if cuda:
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    if cuda:
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / repeats


def timed_interleaved(fns: dict[str, Callable[[], Any]], device: Any = "cpu", warmup: int = 1,
                      rounds: int = 7) -> dict[str, list[float]]:
    """Seconds of every call of each of ``fns``, called in turn, round after round (``warmup`` rounds first,
    not kept): on a shared machine a change of load then falls on all of them alike, and the median of
    per-round ratios (:func:`median_ratio`) is steadier than a ratio of two separate means."""
    out: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(warmup + rounds):
        for name, fn in fns.items():
            t = timed(fn, device, warmup=0, repeats=1)
            if r >= warmup:
                out[name].append(t)
    return out


def median(values: Sequence[float]) -> float:
    """The median of ``values``."""
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2


def median_ratio(num: Sequence[float], den: Sequence[float]) -> float:
    """The median over rounds of ``num[i] / den[i]`` (:func:`timed_interleaved`)."""
    return median([a / b for a, b in zip(num, den)])


def spread(values: Sequence[float]) -> float:
    """How noisy a timing was: (max − min) / median, e.g. 0.3 for ±15 %."""
    return (max(values) - min(values)) / median(values)


def timed_result(fn: Callable[[], T], device: Any = "cpu", warmup: int = 0, repeats: int = 1) -> tuple[T, float]:
    """:func:`timed`, and what the last call returned; by default one call and no warm-up: for work that is too
    long to repeat or whose result the benchmark goes on with."""
    last: list = [None]

    def call() -> None:
        last[0] = fn()

    seconds = timed(call, device, warmup, repeats)
    return last[0], seconds


def macs(fn: Callable[[], Any]) -> float:
    """Multiply-accumulates of one call of ``fn``: ``torch.utils.flop_counter.FlopCounterMode``'s FLOPs / 2.

    Stage I's splat runs as the straightforward one meanwhile (``CameraToBEV.fast_splat = False``: a scatter,
    which counts no multiply-adds): the counter would take the default splat's sparse product for the dense
    ``(B·H·W) × (B·h·w)`` matrix product it is not."""
    from torch.utils.flop_counter import FlopCounterMode

    from bev2pr.bev import CameraToBEV

    CameraToBEV.fast_splat = False
    try:
        with FlopCounterMode(display=False) as fc:
            fn()
    finally:
        CameraToBEV.fast_splat = True
    return fc.get_total_flops() / 2


def device_summary(device: Any, threads: int) -> str:
    """What a timing ran on: ``"2 threads"`` on the CPU, the GPU's name on CUDA."""
    import torch

    return f"{threads} threads" if str(device).split(":")[0] == "cpu" else torch.cuda.get_device_name()


# --- inputs --------------------------------------------------------------------------------------------------------

def camera_batch(b: int, w: int, h: int, device: Any) -> dict:
    """A synthetic Stage I / Stage II batch of ``b`` random ``w``×``h`` uint8 images from the front camera of a
    nuScenes-like car: 1600×900 intrinsics, resized and cropped to ``w``×``h`` (``ResizeCrop``), the synthetic
    town's camera mount 1.5 m above the ego origin, through :func:`bev2pr.geometry.camera_tensors`. Keys: ``image``,
    each of ``CAMERA_KEYS``, and ``cams`` (those four in order: ``model(batch["image"], *batch["cams"])``)."""
    import numpy as np
    import torch

    from bev2pr.data.transforms import ResizeCrop
    from bev2pr.geometry import CAMERA_KEYS, camera_tensors
    from bev2pr.synth.nuscenes_format import camera_mount_rotation, scaled_intrinsics

    W0, H0 = 1600, 900
    one = camera_tensors(scaled_intrinsics(W0, H0), camera_mount_rotation(1.0), np.array([0.0, 0.0, 1.5]),
                         *ResizeCrop((w, h)).matrices(W0, H0))
    cams = [one[k].expand(b, *one[k].shape).to(device) for k in CAMERA_KEYS]
    return {"image": torch.randint(0, 256, (b, 3, h, w), dtype=torch.uint8, device=device),
            **dict(zip(CAMERA_KEYS, cams)), "cams": cams}


def timm_efficientnet_b0(device: Any):
    """Plain timm ``efficientnet_b0`` (random weights, eval mode): the baseline of the cost tables."""
    import timm

    return timm.create_model("efficientnet_b0", pretrained=False).to(device).eval()


# --- peak memory in a fresh process --------------------------------------------------------------------------------

def proc_status_kib(field: str) -> int:
    """A memory field of /proc/self/status (Linux), in KiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def memory_mark(device: Any) -> int:
    """Start measuring a step's peak memory: the resident set now (KiB); on CUDA, reset the allocator's peak."""
    before = proc_status_kib("VmRSS")
    if is_cuda(device):
        import torch

        torch.cuda.reset_peak_memory_stats()
    return before


def peak_memory_mib(device: Any, mark: int) -> float:
    """Peak memory since :func:`memory_mark` (MiB). CUDA: the allocator's peak. CPU: the process's peak resident
    set (VmHWM, not ru_maxrss: that keeps the forking parent's peak across exec) above the mark."""
    if is_cuda(device):
        import torch

        return torch.cuda.max_memory_allocated() / 2**20
    return (proc_status_kib("VmHWM") - mark) / 1024


def report_peak_memory(device: Any, mark: int) -> None:
    """In the fresh process: print the peak since ``mark``, as the line :func:`fresh_process_peak_memory` reads."""
    print(json.dumps({"peak_mib": peak_memory_mib(device, mark)}))


def fresh_process_peak_memory(argv: Sequence[str]) -> float:
    """Run ``python *argv`` (a script and its options: it ends with :func:`report_peak_memory`) and return the peak
    it reports (MiB); NaN when it fails."""
    out = subprocess.run([sys.executable, *argv], capture_output=True, text=True)
    if out.returncode != 0:
        return float("nan")
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_mib"]


# --- command line --------------------------------------------------------------------------------------------------

def parse_size(text: str) -> tuple[int, int]:
    """``"704x256"`` → ``(704, 256)`` (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 704x256, not {text!r}") from None
    return w, h


AUTO = object()  # --device: cuda where torch sees one, else cpu

#: The options several benchmarks take, by name (``val_fraction`` is ``--val-fraction``): ``add_argument``'s
#: keywords. A script picks the ones it takes and may give each its own default.
OPTIONS: dict[str, dict[str, Any]] = {
    "batch": {"type": int, "default": 4, "help": "images per batch (default: %(default)s)"},
    "size": {"type": parse_size, "default": "704x256", "metavar": "WxH",
             "help": "input image size, width x height (default: %(default)s)"},
    "device": {"default": AUTO, "help": "torch device (default: %(default)s)"},
    "threads": {"type": int, "default": 2, "help": "CPU threads (default: %(default)s)"},
    "seed": {"type": int, "default": 0, "help": "random seed (default: %(default)s)"},
    "dim": {"type": int, "default": 640, "help": "descriptor dimension (default: %(default)s)"},
    "dataroot": {"default": "data/synth", "help": "the dataset, nuScenes layout (default: %(default)s)"},
    "index": {"default": "data/synth-index", "help": "its VPR-NuScenes index (default: %(default)s)"},
    "cache": {"default": "data/cache", "help": "folder of the image and feature caches (default: %(default)s)"},
    "val_fraction": {"type": float, "default": 0.15,
                     "help": "training scenes carved off for validation; Stage I and Stage II must carve the same "
                             "(default: %(default)s)"},
    # The fresh-process memory probe of bev.py and vpr.py: the script runs itself with --mode infer|train.
    "mode": {"help": argparse.SUPPRESS},
    "memory": {"action": argparse.BooleanOptionalAction, "default": True,
               "help": "measure peak memory, each in a fresh process (default: %(default)s)"},
}


def add_common_arguments(parser: argparse.ArgumentParser, *names: str, **defaults: Any) -> argparse.ArgumentParser:
    """Add the shared options ``names`` (keys of :data:`OPTIONS`) to ``parser``, then those in ``defaults`` with
    the script's own default, e.g. ``add_common_arguments(ap, "threads", batch=32, device="cpu")``."""
    for name in [*names, *(k for k in defaults if k not in names)]:
        if name not in OPTIONS:
            raise KeyError(f"no shared option {name!r}: one of {', '.join(OPTIONS)}")
        kw = dict(OPTIONS[name])
        if name in defaults:
            kw["default"] = defaults[name]
        if kw.get("default") is AUTO:
            import torch

            kw["default"] = "cuda" if torch.cuda.is_available() else "cpu"
        parser.add_argument("--" + name.replace("_", "-"), **kw)
    return parser


def argument_parser(doc: str | None, *names: str, **defaults: Any) -> argparse.ArgumentParser:
    """A benchmark's parser: its docstring as the description (kept as written), with the shared options
    ``names`` and ``defaults`` (:func:`add_common_arguments`)."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    return add_common_arguments(parser, *names, **defaults)


def apply_common_arguments(args: argparse.Namespace, threads_for: Sequence[str] = ("torch",)) -> argparse.Namespace:
    """Apply the shared options that set up the process: ``--threads`` to each library in ``threads_for``
    (``"torch"``: ``torch.set_num_threads``, ``"faiss"``: ``faiss.omp_set_num_threads``). The seed, device, batch
    and size are the script's to use."""
    threads = getattr(args, "threads", None)
    if threads is not None:
        for library in threads_for:
            if library == "torch":
                import torch

                torch.set_num_threads(threads)
            elif library == "faiss":
                import faiss

                faiss.omp_set_num_threads(threads)
            else:
                raise ValueError(f"threads_for: torch or faiss, not {library!r}")
    return args
