"""RecallAtK.compute on 7,265 × 640-d descriptors (the size of VPR-NuScenes' test split) vs brute force.

    python benchmarks/recall.py [--samples 7265] [--dim 640]

The brute force computes the full distance matrix with numpy, masks the same-scene frames and sorts
every row; both must give the same recalls.
"""
from __future__ import annotations

import _common
import numpy as np
import torch

from bev2pr.eval import RecallAtK, RetrievalGroundTruth


def brute_force(desc, gt: RetrievalGroundTruth, ks=(1, 5, 10)):
    sq = (desc**2).sum(1)
    d = sq[:, None] + sq[None] - 2 * desc @ desc.T
    d[gt.scene[:, None] == gt.scene[None]] = np.inf
    d[gt.split[:, None] != gt.split[None]] = np.inf
    n = len(desc)
    pos = np.zeros((n, n), bool)
    pos[gt.positives[:, 0], gt.positives[:, 1]] = True
    q = np.nonzero(pos.any(1))[0]
    order = np.argsort(d[q], axis=1)[:, : max(ks)]
    hit = np.cumsum(pos[q[:, None], order], axis=1) > 0
    return {k: 100.0 * hit[:, k - 1].mean() for k in ks}


def main() -> None:
    ap = _common.argument_parser(__doc__)
    ap.add_argument("--samples", type=int, default=7265, help="descriptors (default: %(default)s)")
    _common.add_common_arguments(ap, "dim")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.samples
    scene = np.arange(n) // 30
    place = rng.integers(0, n // 6, n)
    desc = rng.normal(size=(n, args.dim)).astype(np.float32)
    centres = rng.normal(size=(n // 6, args.dim)).astype(np.float32)
    desc = (0.3 * centres[place] + 1.0 * desc).astype(np.float32)  # samples of one place are close
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    same = (place[:, None] == place[None]) & (scene[:, None] != scene[None])
    pos = np.argwhere(same)
    difficulty = rng.choice(["easy", "semi_hard", "hard"], n)
    gt = RetrievalGroundTruth(scene, np.zeros(n, int), difficulty, pos)
    metric = RecallAtK(gt)
    metric.update(torch.from_numpy(desc), torch.arange(n))
    out, t_fast = _common.timed_result(metric.compute)
    ref, t_slow = _common.timed_result(lambda: brute_force(desc, gt))
    print(f"{n} x {args.dim}-d descriptors, {int(out['queries'])} queries, torch threads {torch.get_num_threads()}")
    print(f"{'method':<24}{'seconds':>9}{'ratio':>8}{'R@1':>8}{'R@5':>8}{'R@10':>8}")
    print(f"{'RecallAtK (faiss)':<24}{t_fast:>9.3f}{1.0:>8.1f}" + "".join(f"{out[f'recall@{k}']:>8.2f}"
                                                                      for k in (1, 5, 10)))
    print(f"{'brute force (numpy)':<24}{t_slow:>9.3f}{t_slow / t_fast:>8.1f}" + "".join(f"{ref[k]:>8.2f}"
                                                                                   for k in (1, 5, 10)))
    print(f"identical: {all(abs(out[f'recall@{k}'].item() - ref[k]) < 1e-9 for k in (1, 5, 10))}")


if __name__ == "__main__":
    main()
