"""Stage II cost: BEV2PRNet against the single-stream network and plain timm efficientnet_b0, in one run.

    python benchmarks/vpr.py [--batch 4] [--size 704x256] [--device cpu|cuda] [--threads 2] [--tuples 2]
                             [--rounds 9] [--no-memory]

Prints (1) descriptor extraction time of BEV²PR (Conv-AP, two streams), of the single-stream network (the
same visual stream on the same bottom, no structural stream) and of timm ``efficientnet_b0.forward_features``
on the same batch, called in turn for ``--rounds`` rounds (medians, and the median of per-round ratios), with
ratios (target: two-stream ≤ 1.5× single-stream), the two-stream network also with Stage I's straightforward
splat (``CameraToBEV.fast_splat = False``: the lift, ground prior and cells every call, the full depth ⊗
context product); (2) where the time of a two-stream forward goes, part by part, with the straightforward
and with the default splat; (3) MACs, time and output size of every part; (4) peak memory of extraction and
of a training step for both networks, each in a fresh process (CUDA: allocator peak; CPU: peak resident set
above the resident set before the step);
(5) a training step (tuples of 1 query + 1 positive + 6 negatives) two-stream against single-stream,
from images and from cached frozen features; (6) hard-negative mining (``negative_mining``): re-describing
the training samples from cached features and ranking each query's pool, as a share of an epoch trained from
cached features (``--train-rows`` samples, ``--queries`` tuples; default: the synthetic town's 480 and 337);
(7) GeM (learnable p) against SPoC and against ``pow``. Random weights: cost does not depend on them.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import _common
import numpy as np
import torch
import torch.nn.functional as F

from bev2pr.aggregators import PAPER_640, create_aggregator
from bev2pr.bev import CameraToBEV
from bev2pr.vpr import BEV2PRNet, HardNegativeSampler, MultiHeadTripletLoss, TupleMiner, tuple_labels

TUPLE = 8  # query, positive, six negatives
TARGET = 1.5  # two-stream ÷ single-stream extraction time (issue 38; 1.67× with the straightforward splat)


@contextmanager
def straightforward_splat(stage1: CameraToBEV) -> Iterator[None]:
    """Stage I's splat as first written, for the duration: lift, ground prior and cells every call, and the
    ``(B, D, h, w, C)`` product pooled by ``VoxelPooling.forward``."""
    stage1.fast_splat = False
    try:
        yield
    finally:
        del stage1.fast_splat  # back to the class default


def forward_parts(two: BEV2PRNet, b: dict) -> dict[str, Callable[[], object]]:
    """The two-stream forward (eval, no grad) cut into its parts, each a call on the previous parts' outputs
    (computed here once). Stage I's ``fast_splat`` at the time of the call picks the splat: the straightforward
    one lifts, computes the prior and the cells (the geometry row) and forms the ``(B, D, h, w, C)`` product for
    ``VoxelPooling.forward`` (the splat row); the default one looks the geometry up and multiplies a sparse
    matrix of the depth weights by the context (``VoxelPooling.pool_outer``)."""
    s1, trunk, cams, B = two.stage1, two.stage1.trunk, b["cams"], len(b["image"])
    D = len(s1.depths)
    f11 = trunk.bottom(trunk.normalize(b["image"]))
    f16 = s1.trunk.top(f11)

    def head():
        out = s1.image_head(f11, f16).float()
        return F.interpolate(out, scale_factor=s1.frustum_upsample, mode="bilinear", align_corners=False)

    out = head()
    hw, logits, context = out.shape[-2:], out[:, :D], out[:, D:]
    points = s1.lift_points(hw, *cams)

    def geometry():
        if s1._geometry_cacheable():
            return s1.frustum_geometry(hw, *cams)
        p = s1.lift_points(hw, *cams)
        return s1.depth_prior(p), s1.splat.cells(p.reshape(B, -1, 3))

    def splat():
        if s1._geometry_cacheable():
            prior, plans = s1.frustum_geometry(hw, *cams)  # a lookup (the geometry row times a new camera)
            return s1.splat.pool_outer(plans, (logits + s1.prior_scale * prior).softmax(dim=1), context)
        prob = (logits + s1.prior_scale * s1.depth_prior(points)).softmax(dim=1)
        feats = prob.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)
        return s1.splat(points.reshape(B, -1, 3), feats.reshape(B, -1, feats.shape[-1]))

    bev = s1.splat_features(f11, f16, *cams)
    tap = s1.encoder.encode(bev)[-1]
    f_v = two.aggregator(two.visual_head(two.visual_top(f11)))

    def structural_and_fusion():
        f_s = two.structural_pool(two.refinement(tap))
        return F.normalize(torch.cat([two.w_v * f_v, two.w_s * f_s], dim=1), dim=1)

    return {
        "shared bottom (blocks 1-11)": lambda: trunk.bottom(trunk.normalize(b["image"])),
        "visual: blocks 12-16, head, Conv-AP": lambda: two.aggregator(two.visual_head(two.visual_top(f11))),
        "Stage I blocks 12-16": lambda: s1.trunk.top(f11),
        "depth/context head, up ×2": head,
        "lift, ground prior, cells": geometry,
        "splat (depth ⊗ context → cells)": splat,
        "BEV encoder (down path)": lambda: s1.encoder.encode(bev)[-1],
        "refinement, GeM, fusion": structural_and_fusion,
    }


def networks(device: str) -> dict[str, BEV2PRNet]:
    torch.manual_seed(0)
    stage1 = CameraToBEV()
    two = BEV2PRNet(stage1, "convap", PAPER_640["convap"]).to(device).eval()
    one = BEV2PRNet(stage1, "convap", PAPER_640["convap"], structural=False).to(device).eval()
    return {"two-stream": two, "single-stream": one}


def _with_splat(two: BEV2PRNet, b: dict):
    with straightforward_splat(two.stage1):
        return two.embed(b["image"], *b["cams"])


def train_step(net: BEV2PRNet, b: dict, n_tuples: int, frozen: dict | None, opt) -> None:
    loss_fn, miner = MultiHeadTripletLoss(), TupleMiner(TUPLE, 1)
    net.train()
    out = net.from_frozen(frozen) if frozen is not None else net(b["image"], *b["cams"])
    labels = tuple_labels(n_tuples, TUPLE, 1, device=out.fused.device)
    heads = list(out) if net.structural else [out.fused, None, None]  # one loss for one descriptor, as BEV2PRModule
    loss = loss_fn(heads, labels, miner(out.fused, labels))["loss"]
    opt.zero_grad()
    loss.backward()
    opt.step()


def peak_memory_child(args) -> None:
    """In a fresh process: peak memory of one extraction (``mode=infer``) or training step (``mode=train``)."""
    w, h = args.size
    net = networks(args.device)[args.net]
    n = args.tuples * TUPLE if args.mode == "train" else args.batch
    b = _common.camera_batch(n, w, h, args.device)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-5)
    mark = _common.memory_mark(args.device)
    if args.mode == "infer":
        with torch.no_grad():
            net.embed(b["image"], *b["cams"])
    else:
        train_step(net, b, args.tuples, None, opt)
    _common.report_peak_memory(args.device, mark)


def main() -> None:
    ap = _common.argument_parser(__doc__, "batch", "size", "device", "threads", "mode", "memory")
    ap.add_argument("--tuples", type=int, default=2, help="tuples (of 8 images) per training batch")
    ap.add_argument("--train-rows", type=int, default=480, help="training samples that mining re-describes")
    ap.add_argument("--queries", type=int, default=337, help="training tuples of an epoch (one per query)")
    ap.add_argument("--pool", type=int, default=1000, help="negative_mining.pool")
    ap.add_argument("--rounds", type=int, default=9, help="rounds of the side-by-side timings (medians)")
    ap.add_argument("--net", help=argparse.SUPPRESS)
    args = _common.apply_common_arguments(ap.parse_args())
    if args.mode:
        return peak_memory_child(args)

    w, h = args.size
    dev, B = args.device, args.batch
    nets = networks(dev)
    two, one = nets["two-stream"], nets["single-stream"]
    plain = _common.timm_efficientnet_b0(dev)
    b = _common.camera_batch(B, w, h, dev)
    x_float = two.stage1.trunk.normalize(b["image"])
    print(f"BEV2PRNet (Conv-AP, 640-d) at {w}x{h}, batch {B}, {dev}, {_common.device_summary(dev, args.threads)}")
    extract = {
        "two-stream (BEV²PR)": lambda: two.embed(b["image"], *b["cams"]),
        "two-stream, straightforward splat": lambda: _with_splat(two, b),
        "single-stream": lambda: one.embed(b["image"], *b["cams"]),
        "timm forward_features": lambda: plain.forward_features(x_float),
    }
    with torch.no_grad():
        ts = _common.timed_interleaved(extract, dev, rounds=args.rounds)
    t_one, t_timm = ts["single-stream"], ts["timm forward_features"]
    print(f"{'descriptor extraction':<37}{'ms/batch':>10}{'÷ single':>10}{'÷ timm':>8}{'spread':>8}")
    for name, t in ts.items():
        print(f"{name:<37}{1e3 * _common.median(t):>10.1f}{_common.median_ratio(t, t_one):>10.2f}"
              f"{_common.median_ratio(t, t_timm):>8.2f}{_common.spread(t):>8.2f}")
    ratio = _common.median_ratio(ts["two-stream (BEV²PR)"], t_one)
    print(f"two-stream ÷ single-stream: {ratio:.2f}× (target ≤ {TARGET}×: {'met' if ratio <= TARGET else 'NOT met'}; "
          f"median of {args.rounds} rounds; spread: (max − min) / median of each row)")

    # Where the time of a two-stream forward goes: each part as run, and with the straightforward splat.
    with torch.no_grad():
        parts = forward_parts(two, b)
        with straightforward_splat(two.stage1):
            plain_parts = forward_parts(two, b)

        def slow(fn):
            def call():
                with straightforward_splat(two.stage1):
                    return fn()
            return call

        rows = {**{("as run", k): f for k, f in parts.items()}, **{("straight", k): slow(f) for k, f in
                                                                   plain_parts.items()}}
        tp = _common.timed_interleaved(rows, dev, rounds=args.rounds)
    med = {k: _common.median(v) for k, v in tp.items()}
    total = {m: sum(v for (mm, _), v in med.items() if mm == m) for m in ("straight", "as run")}
    print(f"\n{'two-stream forward, where the time goes':<37}{'straightforward':>16}{'':>6}{'as run':>10}{'':>6}")
    print(f"{'(ms/batch, median; % of the sum)':<37}{'splat ms':>16}{'%':>6}{'ms':>10}{'%':>6}")
    for name in parts:
        a, c = med["straight", name], med["as run", name]
        print(f"{name:<37}{1e3 * a:>16.1f}{100 * a / total['straight']:>6.1f}{1e3 * c:>10.1f}"
              f"{100 * c / total['as run']:>6.1f}")
    print(f"{'sum of the parts':<37}{1e3 * total['straight']:>16.1f}{'':>6}{1e3 * total['as run']:>10.1f}")
    s1 = two.stage1
    hw = (h // 16 * s1.frustum_upsample, w // 16 * s1.frustum_upsample)

    def new_camera():
        s1.__dict__.pop("_geometry_cache", None)
        return s1.frustum_geometry(hw, *b["cams"])

    t_new = _common.median(_common.timed_interleaved({"new": new_camera}, dev, rounds=3)["new"])
    print(f"(as run, the lift, prior and cells are a cache lookup: the {B} images share one camera; a camera not "
          f"seen before costs {1e3 * t_new:.1f} ms once, and CameraToBEV keeps {s1.GEOMETRY_CACHE_SIZE})")

    # Per part: MACs per image, time per batch, output size per image.
    with torch.no_grad():
        fro = two.frozen(b["image"], *b["cams"])
        f11, bev = fro["block11"], fro["bev"]
        f16 = two.visual_top(f11)
        head = two.visual_head(f16)
        ref = two.refinement(bev)
        f_v, f_s = two.aggregator(head), two.structural_pool(ref)
        trunk = two.stage1.trunk
        parts = {
            "shared bottom (blocks 1-11)": (lambda: trunk.bottom(trunk.normalize(b["image"])), f11),
            "visual top (blocks 12-16)": (lambda: two.visual_top(f11), f16),
            "visual head (conv_head, 1280 ch)": (lambda: two.visual_head(f16), head),
            "aggregator (Conv-AP)": (lambda: two.aggregator(head), f_v),
            "frozen Stage I to the tap": (lambda: two.stage1.bev_features(f11, *b["cams"]), bev),
            "feature refinement": (lambda: two.refinement(bev), ref),
            "GeM": (lambda: two.structural_pool(ref), f_s),
            "trainable parts and fusion (from_frozen)": (lambda: two.from_frozen(fro), None),
        }
        print(f"\n{'part':<42}{'GMAC/img':>10}{'ms/batch':>10}{'out KiB/img':>13}")
        for name, (fn, out) in parts.items():
            size = f"{out[0].numel() * 4 / 1024:>13.1f}" if out is not None else f"{'':>13}"
            gmac, ms = _common.macs(fn) / B / 1e9, 1e3 * _common.timed(fn, dev, repeats=3)
            print(f"{name:<42}{gmac:>10.3f}{ms:>10.1f}{size}")
        for name, net in nets.items():
            gmac = _common.macs(lambda net=net: net.embed(b["image"], *b["cams"])) / B / 1e9
            print(f"{'whole ' + name:<42}{gmac:>10.3f}")
        print(f"{'timm forward_features':<42}{_common.macs(lambda: plain.forward_features(x_float)) / B / 1e9:>10.3f}")
        print(f"(the feature cache holds block 11 and the tap: {(f11[0].numel() + bev[0].numel()) * 2 / 1024:.0f} KiB "
              f"per image in float16)")

    if args.memory:  # peak memory, each in a fresh process
        print(f"\n{'peak memory (MiB)':<34}{'extraction':>12}{'train step':>12}")
        for name in nets:
            peaks = [_common.fresh_process_peak_memory([__file__, "--mode", mode, "--net", name, "--batch", str(B),
                                                        "--tuples", str(args.tuples), "--size", f"{w}x{h}",
                                                        "--device", dev, "--threads", str(args.threads)])
                     for mode in ("infer", "train")]
            print(f"{name:<34}{peaks[0]:>12.0f}{peaks[1]:>12.0f}")

    # Training step: from images and from cached frozen features.
    n = args.tuples * TUPLE
    bt = _common.camera_batch(n, w, h, dev)
    times = {}
    for cached in (False, True):
        for name, net in nets.items():
            opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-5)
            with torch.no_grad():
                fro = {k: v.float() for k, v in net.frozen(bt["image"], *bt["cams"]).items()} if cached else None
            step = lambda net=net, fro=fro, opt=opt: train_step(net, bt, args.tuples, fro, opt)  # noqa: E731
            times[name, cached] = _common.timed(step, dev, repeats=2)
    print(f"\n{f'training step, {args.tuples} tuples × {TUPLE} images':<40}{'ms':>10}{'÷ single from images':>22}")
    for (name, cached), t in times.items():
        label = f"{name}, {'cached features' if cached else 'images'}"
        print(f"{label:<40}{1e3 * t:>10.1f}{t / times['single-stream', False]:>22.2f}")

    # Hard-negative mining: describe every training sample (eval, from cached features), rank each query's pool.
    print(f"\n{'hard-negative mining, per epoch':<40}{'s':>10}{'share of an epoch':>20}")
    for name, net in nets.items():
        epoch_s = times[name, True] * args.queries / args.tuples
        with torch.no_grad():
            fro = {k: v.float()[:B] for k, v in net.frozen(bt["image"], *bt["cams"]).items()}
            net.eval()
            describe_s = (_common.timed(lambda net=net, fro=fro: net.from_frozen(fro), dev, repeats=3)
                          * args.train_rows / B)
        desc = torch.randn(args.train_rows + args.pool, net.descriptor_dim).numpy()
        sampler, cand = HardNegativeSampler(desc, args.pool), torch.arange(1, len(desc)).numpy()
        rng = np.random.default_rng(0)
        rank_s = _common.timed(lambda s=sampler, c=cand, r=rng: s(0, c, 6, r), "cpu", repeats=20) * args.queries
        print(f"{name + ', describe + rank':<40}{describe_s + rank_s:>10.2f}{(describe_s + rank_s) / epoch_s:>20.2f}")

    x = torch.rand(32, 320, 8, 22, device=dev, requires_grad=True)
    print(f"\n{'aggregator, 32 × 320 × 8 × 22':<34}{'fwd+bwd ms':>12}{'÷ SPoC':>8}")
    aggs = {"spoc": create_aggregator("spoc", 320, out_dim=640).to(dev),
            "gem": create_aggregator("gem", 320, out_dim=640).to(dev)}

    def pow_gem() -> torch.Tensor:  # the textbook form, for reference
        g = aggs["gem"]
        return g.proj(x.clamp(min=g.eps).pow(g.p).mean((2, 3)).pow(1.0 / g.p))

    fns = {"SPoC": lambda: aggs["spoc"](x), "GeM (exp·log, ours)": lambda: aggs["gem"](x),
           "GeM with pow(tensor p)": pow_gem}
    t_spoc = None
    for name, fn in fns.items():
        t = _common.timed(lambda fn=fn: fn().sum().backward(), dev, repeats=10)
        t_spoc = t if t_spoc is None else t_spoc
        print(f"{name:<34}{1e3 * t:>12.2f}{t / t_spoc:>8.1f}")


if __name__ == "__main__":
    main()
