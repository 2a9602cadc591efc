"""Forward+backward time and parameter count of each aggregator; vectorised NetVLAD vs a loop.

    python benchmarks/aggregators.py [--batch 32] [--repeats 10] [--device cpu]

Input: a (B, 320, 8, 22) map, EfficientNet-B0 block 16 at 256x704. Every aggregator outputs 640-d.
"""
from __future__ import annotations

import _common
import torch
import torch.nn.functional as F

from bev2pr.aggregators import PAPER_640, NetVLAD, create_aggregator


def netvlad_loop(agg: NetVLAD, x: torch.Tensor) -> torch.Tensor:
    """Reference: the same NetVLAD with a Python loop over clusters."""
    x = agg.local_features(x)
    soft = F.softmax(agg.assign(x).flatten(2), dim=1)
    xf = x.flatten(2)
    parts = []
    for r in range(agg.num_clusters):
        res = (xf - agg.centroids[r][None, :, None]) * soft[:, r : r + 1]
        parts.append(F.normalize(res.sum(-1), dim=1))
    v = F.normalize(torch.cat(parts, dim=1), dim=1)
    return v if isinstance(agg.proj.proj, torch.nn.Identity) else F.normalize(agg.proj(v), dim=1)


def time_fb(fn, x: torch.Tensor, repeats: int) -> float:
    """Milliseconds per forward+backward of ``fn`` on ``x`` (one warm-up call)."""
    def step():
        xi = x.detach().requires_grad_(True)
        fn(xi).sum().backward()

    return 1e3 * _common.timed(step, x.device, warmup=1, repeats=repeats)


def main() -> None:
    ap = _common.argument_parser(__doc__, batch=32)
    ap.add_argument("--repeats", type=int, default=10, help="timed calls of each (default: %(default)s)")
    _common.add_common_arguments(ap, device="cpu")
    args = ap.parse_args()
    torch.manual_seed(0)
    x = torch.randn(args.batch, 320, 8, 22, device=args.device)
    print(f"batch {args.batch}, input 320x8x22, device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"{'aggregator':<12} {'out_dim':>7} {'params':>10} {'fwd+bwd ms':>11}")
    for name, kw in PAPER_640.items():
        agg = create_aggregator(name, 320, out_dim=640, **kw).to(args.device)
        n = sum(p.numel() for p in agg.parameters())
        print(f"{name:<12} {agg.out_dim:>7} {n:>10,} {time_fb(agg, x, args.repeats):>11.2f}")
    print()
    print(f"{'NetVLAD K':<10} {'vectorised ms':>14} {'loop ms':>9} {'loop/vectorised':>16} {'max |diff|':>11}")
    for k in (10, 64):
        agg = NetVLAD(320, num_clusters=k, local_dim=64 if k == 10 else None).to(args.device)
        with torch.no_grad():
            diff = (agg(x) - netvlad_loop(agg, x)).abs().max().item()
        tv = time_fb(agg, x, args.repeats)
        tl = time_fb(lambda t, a=agg: netvlad_loop(a, t), x, args.repeats)
        print(f"{k:<10} {tv:>14.2f} {tl:>9.2f} {tl / tv:>16.2f} {diff:>11.1e}")


if __name__ == "__main__":
    main()
