"""Stage I cost: CameraToBEV against plain timm efficientnet_b0, per part, in one run.

    python benchmarks/bev.py [--batch 4] [--size 704x256] [--device cpu|cuda] [--threads 2] [--no-memory]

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

import _common
import numpy as np
import torch

from bev2pr.bev import CameraToBEV, DepthBins, VoxelPooling
from bev2pr.geometry import BEVGrid


def naive_splat(points: np.ndarray, feats: np.ndarray, grid: BEVGrid) -> np.ndarray:
    H, W = grid.shape
    out = np.zeros((feats.shape[1], H, W), np.float32)
    for (x, y, z), f in zip(points, feats):
        r, c = int(np.floor((grid.x_max - x) / grid.resolution)), int(np.floor((grid.y_half - y) / grid.resolution))
        if 0 <= r < H and 0 <= c < W and -10 <= z < 10:
            out[:, r, c] += f
    return out


def peak_memory_child(args) -> None:
    """In a fresh process: peak memory of one forward (``mode=infer``) or training step (``mode=train``)."""
    w, h = args.size
    model = CameraToBEV().to(args.device)
    b = _common.camera_batch(args.batch, w, h, args.device)
    # Resident now (model and batch built), against the peak after: what the step itself adds.
    mark = _common.memory_mark(args.device)
    if args.mode == "infer":
        model.eval()
        with torch.no_grad():
            model(b["image"], *b["cams"])
    else:
        model(b["image"], *b["cams"]).mean().backward()
    _common.report_peak_memory(args.device, mark)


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
    w, h = args.size
    b = _common.camera_batch(args.batch, w, h, args.device)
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
        _common.timed(fn, args.device, warmup=1, repeats=1)
    for _ in range(3):
        for name, fn in steps.items():
            times[name].append(_common.timed(fn, args.device, warmup=1, repeats=2))
    base = float(np.median(times[next(iter(times))]))
    print(f"\n{f'training step at {w}x{h}, batch {args.batch}':<50}{'ms':>8}{'ratio':>8}")
    for name, t in times.items():
        print(f"{name:<50}{1e3 * float(np.median(t)):>8.0f}{float(np.median(t)) / base:>8.2f}")


def main() -> None:
    ap = _common.argument_parser(__doc__, "batch", "size", "device", "threads", "mode", "memory")
    ap.add_argument("--recipes", action="store_true", help="only (5), the speed options of a short recipe")
    args = _common.apply_common_arguments(ap.parse_args())
    if args.mode:
        return peak_memory_child(args)
    if args.recipes:
        return recipes(args)

    w, h = args.size
    dev, B = args.device, args.batch
    model = CameraToBEV().to(dev).eval()
    plain = _common.timm_efficientnet_b0(dev)
    b = _common.camera_batch(B, w, h, dev)
    x_float = model.trunk.normalize(b["image"])
    where = _common.device_summary(dev, args.threads)
    print(f"CameraToBEV vs timm efficientnet_b0 at {w}x{h}, batch {B}, {dev}, {where}")
    with torch.no_grad():
        t_ours = _common.timed(lambda: model(b["image"], *b["cams"]), dev)
        t_timm = _common.timed(lambda: plain.forward_features(x_float), dev)
    model.train()
    plain.train()
    t_ours_tr = _common.timed(lambda: model(b["image"], *b["cams"]).mean().backward(), dev, repeats=3)
    t_timm_tr = _common.timed(lambda: plain.forward_features(x_float).mean().backward(), dev, repeats=3)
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
            print(f"{name:<30}{_common.macs(fn) / B / 1e9:>10.3f}{1e3 * _common.timed(fn, dev, repeats=3):>10.1f}")
    print(f"(frustum: {P.shape[1]:,} points per image; splat grid {model.splat_grid.shape}; the splat and the lift "
          f"are gathers and scatters, no multiply-adds)")

    if args.memory:  # peak memory, each in a fresh process
        print(f"\n{'peak memory (MiB)':<22}{'forward':>10}{'train step':>12}")
        peaks = [_common.fresh_process_peak_memory([__file__, "--mode", mode, "--batch", str(B), "--size",
                                                    f"{w}x{h}", "--device", dev, "--threads", str(args.threads)])
                 for mode in ("infer", "train")]
        print(f"{'CameraToBEV':<22}{peaks[0]:>10.0f}{peaks[1]:>12.0f}")

    # VoxelPooling against the per-point reference.
    rng = np.random.default_rng(0)
    n, C = 20000, 64
    grid = model.splat_grid
    pts_np = np.stack([rng.uniform(-5, 55, n), rng.uniform(-30, 30, n), rng.uniform(-2, 2, n)], 1).astype(np.float32)
    feats_np = rng.normal(size=(n, C)).astype(np.float32)
    pool = VoxelPooling(grid)
    tp, tf = torch.from_numpy(pts_np)[None], torch.from_numpy(feats_np)[None]
    t_fast = _common.timed(lambda: pool(tp, tf), "cpu", repeats=20)
    ref, t_naive = _common.timed_result(lambda: naive_splat(pts_np, feats_np, grid))
    diff = float(np.abs(pool(tp, tf)[0].numpy() - ref).max())
    print(f"\nVoxelPooling, {n:,} points × {C} channels into {grid.shape}: index_add_ {1e3 * t_fast:.2f} ms, per-point "
          f"reference {1e3 * t_naive:.0f} ms, ratio {t_naive / t_fast:.0f}×, max |diff| {diff:.1e}")


if __name__ == "__main__":
    main()
