"""Stage I cost: CameraToBEV against plain timm efficientnet_b0, per part, in one run.

    python benchmarks/bev.py [--batch 4] [--size 704x256] [--device cpu|cuda] [--threads 2]

    python benchmarks/bev.py --recipes [--size 256x96]    # (5) only

Prints (1) forward time of CameraToBEV and of timm ``efficientnet_b0.forward_features`` on the same batch
and their ratio, inference and training step; (2) the MACs and forward time of every part (trunk,
depth/context head, lift, splat, encoder, head, and the Stage II feature tap); (3) peak memory of a
forward and of a training step (CUDA: allocator peak; CPU: peak resident set of a fresh process above
its resident set before the step);
(4) ``VoxelPooling`` against a per-point Python reference (ratio); (5) the training step of the speed
options a short recipe may take (channels-last, fewer depth bins, a narrower BEV encoder), each against the
default model in the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from bev2pr.bev import CameraToBEV, DepthBins, VoxelPooling  # noqa: E402
from bev2pr.data.transforms import ResizeCrop  # noqa: E402
from bev2pr.geometry import BEVGrid, bev_from_camera  # noqa: E402
from bev2pr.synth.nuscenes_format import camera_mount_rotation, scaled_intrinsics  # noqa: E402


def batch(b: int, w: int, h: int, device: str) -> dict:
    W0, H0 = 1600, 900
    K = torch.tensor(scaled_intrinsics(W0, H0), dtype=torch.float32)
    post_rot, post_tran = ResizeCrop((w, h)).matrices(W0, H0)
    R = camera_mount_rotation(1.0)
    T = torch.tensor(bev_from_camera(R, np.array([0.0, 0.0, 1.5])), dtype=torch.float32)
    return {"image": torch.randint(0, 256, (b, 3, h, w), dtype=torch.uint8, device=device),
            "cams": [K.expand(b, 3, 3).to(device), torch.tensor(post_rot).float().expand(b, 3, 3).to(device),
                     torch.tensor(post_tran).float().expand(b, 3).to(device), T.expand(b, 4, 4).to(device)]}


def timed(fn, device: str, reps: int = 5) -> float:
    fn()
    if device == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    if device == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / reps


def macs(fn) -> float:
    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops() / 2


def naive_splat(points: np.ndarray, feats: np.ndarray, grid: BEVGrid) -> np.ndarray:
    H, W = grid.shape
    out = np.zeros((feats.shape[1], H, W), np.float32)
    for (x, y, z), f in zip(points, feats):
        r, c = int(np.floor((grid.x_max - x) / grid.resolution)), int(np.floor((grid.y_half - y) / grid.resolution))
        if 0 <= r < H and 0 <= c < W and -10 <= z < 10:
            out[:, r, c] += f
    return out


def proc_status_kib(field: str) -> int:
    """A memory field of /proc/self/status (Linux), in KiB."""
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def peak_memory_child(args) -> None:
    """In a fresh process: peak memory of one forward (``mode=infer``) or training step (``mode=train``)."""
    torch.set_num_threads(args.threads)
    w, h = (int(v) for v in args.size.split("x"))
    model = CameraToBEV().to(args.device)
    b = batch(args.batch, w, h, args.device)
    # Resident now (model and batch built), against the peak after: what the step itself adds. VmHWM, not
    # ru_maxrss: the latter keeps the forking parent's peak across exec.
    before = proc_status_kib("VmRSS")
    if args.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    if args.mode == "infer":
        model.eval()
        with torch.no_grad():
            model(b["image"], *b["cams"])
    else:
        model(b["image"], *b["cams"]).mean().backward()
    if args.device == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = (proc_status_kib("VmHWM") - before) / 1024
    print(json.dumps({"peak_mib": peak}))


def cost_arguments(doc: str) -> argparse.ArgumentParser:
    """The options every cost benchmark takes (and ``--mode`` for its fresh-process memory probe)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4, help="images per batch")
    ap.add_argument("--size", default="704x256")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--mode", help=argparse.SUPPRESS)
    return ap


# (5): name → (CameraToBEV keyword arguments, channels-last); the first row is the baseline of the ratios.
RECIPES = {
    "default (NCHW, 41 depth bins, encoder 32-64-128)": ({}, False),
    "channels-last": ({}, True),
    "channels-last, 21 depth bins (step 2 m)": ({"depth": DepthBins(step=2.0)}, True),
    "channels-last, encoder 16-32-64": ({"encoder_channels": (16, 32, 64)}, True),
    "channels-last, 21 depth bins, encoder 16-32-64": ({"depth": DepthBins(step=2.0),
                                                        "encoder_channels": (16, 32, 64)}, True),
}


def recipes(args) -> None:
    """(5): the training step (forward, BCE, backward, Adam) of each recipe, interleaved so that drift in the
    machine's speed spreads over all rows."""
    w, h = (int(v) for v in args.size.split("x"))
    b = batch(args.batch, w, h, args.device)
    steps = {}
    for name, (kwargs, channels_last) in RECIPES.items():
        torch.manual_seed(0)
        model = CameraToBEV(**kwargs).to(args.device).train()
        image = b["image"]
        if channels_last:
            model.to(memory_format=torch.channels_last)
            image = image.contiguous(memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), 1e-3)
        gt = torch.zeros(args.batch, len(model.classes), *model.grid.shape, device=args.device)

        def step(model=model, image=image, opt=opt, gt=gt):
            opt.zero_grad()
            torch.nn.functional.binary_cross_entropy_with_logits(model(image, *b["cams"]), gt).backward()
            opt.step()
        steps[name] = step
    times = {name: [] for name in steps}
    for fn in steps.values():
        timed(fn, args.device, reps=1)
    for _ in range(3):
        for name, fn in steps.items():
            times[name].append(timed(fn, args.device, reps=2))
    base = float(np.median(times[next(iter(times))]))
    print(f"\n{'training step at ' + args.size + ', batch ' + str(args.batch):<50}{'ms':>8}{'ratio':>8}")
    for name, t in times.items():
        print(f"{name:<50}{1e3 * float(np.median(t)):>8.0f}{float(np.median(t)) / base:>8.2f}")


def main() -> None:
    ap = cost_arguments(__doc__)
    ap.add_argument("--recipes", action="store_true", help="only (5), the speed options of a short recipe")
    args = ap.parse_args()
    if args.mode:
        return peak_memory_child(args)
    torch.set_num_threads(args.threads)
    if args.recipes:
        return recipes(args)
    import timm

    w, h = (int(v) for v in args.size.split("x"))
    dev, B = args.device, args.batch
    model = CameraToBEV().to(dev).eval()
    plain = timm.create_model("efficientnet_b0", pretrained=False).to(dev).eval()
    b = batch(B, w, h, dev)
    x_float = model.trunk.normalize(b["image"])
    print(f"CameraToBEV vs timm efficientnet_b0 at {w}x{h}, batch {B}, {dev}"
          + (f", {args.threads} threads" if dev == "cpu" else f", {torch.cuda.get_device_name()}"))
    with torch.no_grad():
        t_ours = timed(lambda: model(b["image"], *b["cams"]), dev)
        t_timm = timed(lambda: plain.forward_features(x_float), dev)
    model.train()
    plain.train()
    t_ours_tr = timed(lambda: model(b["image"], *b["cams"]).mean().backward(), dev, reps=3)
    t_timm_tr = timed(lambda: plain.forward_features(x_float).mean().backward(), dev, reps=3)
    model.eval()
    print(f"{'':<22}{'CameraToBEV ms':>16}{'timm ms':>12}{'ratio':>8}")
    print(f"{'forward (no grad)':<22}{1e3 * t_ours:>16.1f}{1e3 * t_timm:>12.1f}{t_ours / t_timm:>8.2f}")
    print(f"{'forward + backward':<22}{1e3 * t_ours_tr:>16.1f}{1e3 * t_timm_tr:>12.1f}{t_ours_tr / t_timm_tr:>8.2f}")

    # Per part: MACs per image and forward time per batch.
    with torch.no_grad():
        feats = model.trunk(b["image"])
        f11, f16 = feats["block11"], feats["block16"]
        D = len(model.depths)
        out = model.image_head(f11, f16).float()
        up = torch.nn.functional.interpolate(out, scale_factor=model.frustum_upsample, mode="bilinear",
                                             align_corners=False) if model.frustum_upsample > 1 else out
        pts = model.lift_points(up.shape[-2:], *b["cams"])
        prob = up[:, :D].softmax(1)
        pf = (prob.unsqueeze(-1) * up[:, D:].permute(0, 2, 3, 1).unsqueeze(1))
        P, Fe = pts.reshape(B, -1, 3), pf.reshape(B, -1, pf.shape[-1])
        bev = model.splat(P, Fe)
        enc = model.encoder(bev)
        parts = {
            "trunk (blocks 1-16)": lambda: model.trunk(b["image"]),
            "depth/context head": lambda: model.image_head(f11, f16),
            "lift (frustum)": lambda: model.lift_points(up.shape[-2:], *b["cams"]),
            "splat (VoxelPooling)": lambda: model.splat(P, Fe),
            "BEV encoder": lambda: model.encoder(bev),
            "BEV head": lambda: model.head(enc),
            "whole model": lambda: model(b["image"], *b["cams"]),
            "Stage II tap: bottleneck": lambda: model.bev_features(f11, *b["cams"]),
            "Stage II tap: splat": lambda: model.bev_features(f11, *b["cams"], tap="splat"),
            "timm forward_features": lambda: plain.forward_features(x_float),
        }
        print(f"\n{'part':<30}{'GMAC/img':>10}{'ms/batch':>10}")
        for name, fn in parts.items():
            print(f"{name:<30}{macs(fn) / B / 1e9:>10.3f}{1e3 * timed(fn, dev, reps=3):>10.1f}")
    print(f"(frustum: {P.shape[1]:,} points per image; splat grid {model.splat_grid.shape}; the splat and the lift "
          f"are gathers and scatters, no multiply-adds)")

    # Peak memory, each in a fresh process.
    print(f"\n{'peak memory (MiB)':<22}{'forward':>10}{'train step':>12}")
    peaks = []
    for mode in ("infer", "train"):
        out = subprocess.run([sys.executable, __file__, "--mode", mode, "--batch", str(B), "--size", args.size,
                              "--device", dev, "--threads", str(args.threads)], capture_output=True, text=True)
        ok = out.returncode == 0
        peaks.append(json.loads(out.stdout.strip().splitlines()[-1])["peak_mib"] if ok else float("nan"))
    print(f"{'CameraToBEV':<22}{peaks[0]:>10.0f}{peaks[1]:>12.0f}")

    # VoxelPooling against the per-point reference.
    rng = np.random.default_rng(0)
    n, C = 20000, 64
    grid = model.splat_grid
    pts_np = np.stack([rng.uniform(-5, 55, n), rng.uniform(-30, 30, n), rng.uniform(-2, 2, n)], 1).astype(np.float32)
    feats_np = rng.normal(size=(n, C)).astype(np.float32)
    pool = VoxelPooling(grid)
    tp, tf = torch.from_numpy(pts_np)[None], torch.from_numpy(feats_np)[None]
    t_fast = timed(lambda: pool(tp, tf), "cpu", reps=20)
    t0 = time.perf_counter()
    ref = naive_splat(pts_np, feats_np, grid)
    t_naive = time.perf_counter() - t0
    diff = float(np.abs(pool(tp, tf)[0].numpy() - ref).max())
    print(f"\nVoxelPooling, {n:,} points × {C} channels into {grid.shape}: index_add_ {1e3 * t_fast:.2f} ms, per-point "
          f"reference {1e3 * t_naive:.0f} ms, ratio {t_naive / t_fast:.0f}×, max |diff| {diff:.1e}")


if __name__ == "__main__":
    main()
