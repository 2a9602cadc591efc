"""Positives of 34,149 samples (nuScenes trainval CAM_FRONT keyframes; synthetic poses): k-d tree vs O(n²).

    python benchmarks/index.py [--samples 34149] [--seed 0]

Poses: 850 scenes of ~40 frames driving random straight stretches of a 2 km × 2 km grid of streets,
so that places are revisited like in nuScenes' four locations. The brute force compares every pair in
blocks with numpy; both must give the identical set of pairs.
"""
from __future__ import annotations

import _common
import numpy as np

from bev2pr.data.index import build_index_arrays
from bev2pr.protocol import angle_between, positive_pairs


def synthetic_poses(n: int, seed: int):
    rng = np.random.default_rng(seed)
    per_scene = 40
    n_scenes = -(-n // per_scene)
    xs, hs, scene, loc = [], [], [], []
    for s in range(n_scenes):
        horizontal = rng.random() < 0.5
        line = rng.integers(0, 20) * 100.0
        start = rng.uniform(0, 1800)
        step = rng.uniform(2.0, 5.0) * rng.choice([-1, 1])
        along = start + step * np.arange(per_scene)
        lateral = line + rng.normal(0, 1.5, per_scene)
        xy = np.stack([along, lateral], 1) if horizontal else np.stack([lateral, along], 1)
        h = (0.0 if step > 0 else np.pi) if horizontal else (np.pi / 2 if step > 0 else -np.pi / 2)
        xs.append(xy)
        hs.append(h + rng.normal(0, 0.05, per_scene))
        scene += [f"scene-{s:04d}"] * per_scene
        loc += [["boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage"][s % 4]] \
            * per_scene
    return (np.concatenate(xs)[:n], np.concatenate(hs)[:n], np.array(scene)[:n], np.array(loc)[:n])


def brute_force(xy, heading, scene, loc, dist=10.0, angle=30.0, block=2048):
    out = []
    for a in range(0, len(xy), block):
        d = np.linalg.norm(xy[a:a + block, None] - xy[None], axis=-1)
        ok = d < dist
        ok &= angle_between(heading[a:a + block, None], heading[None]) < np.deg2rad(angle)
        ok &= (scene[a:a + block, None] != scene[None]) & (loc[a:a + block, None] == loc[None])
        i, j = np.nonzero(ok)
        i = i + a
        keep = i < j
        out.append(np.stack([i[keep], j[keep]], 1))
    pairs = np.concatenate(out)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def main() -> None:
    ap = _common.argument_parser(__doc__)
    ap.add_argument("--samples", type=int, default=34149, help="poses (default: %(default)s)")
    _common.add_common_arguments(ap, "seed")
    args = ap.parse_args()
    xy, heading, scene, loc = synthetic_poses(args.samples, args.seed)
    fast, t_fast = _common.timed_result(lambda: positive_pairs(xy, heading, scene, loc))
    slow, t_slow = _common.timed_result(lambda: brute_force(xy, heading, scene, loc))
    n_scenes = len(set(scene))
    cond = np.array(["day", "night", "day_rain", "night_rain"])[np.random.default_rng(1).integers(0, 4, n_scenes)]
    scene_cond = cond[np.array([int(s[-4:]) for s in scene])]
    cam = xy - 25.0 * np.stack([np.cos(heading), np.sin(heading)], 1)
    _, t_full = _common.timed_result(lambda: build_index_arrays(scene, loc, scene_cond, cam, heading))
    print(f"{args.samples} samples, {len(fast)} positive pairs")
    print(f"{'method':<28}{'seconds':>10}{'ratio':>9}")
    print(f"{'k-d tree (positive_pairs)':<28}{t_fast:>10.3f}{1.0:>9.1f}")
    print(f"{'brute force O(n^2)':<28}{t_slow:>10.3f}{t_slow / t_fast:>9.1f}")
    print(f"{'whole index (pairs+split)':<28}{t_full:>10.3f}{t_full / t_fast:>9.1f}")
    print(f"identical pairs: {np.array_equal(fast, slow)}")


if __name__ == "__main__":
    main()
