"""Scenes: ~20 s drives at 2 Hz keyframes along loops of the town that revisit the same streets.

A loop is the boundary of a rectangle of blocks, driven in either direction in one of the lanes on
the traffic side; corners are rounded. Positions are the ego-vehicle origin (rear axle) on the ground.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bev2pr.protocol import CONDITIONS
from bev2pr.synth.world import LANE_WIDTH, Town, densify

KEYFRAME_DT_US = 500_000  # 2 Hz
FRAMES_PER_SCENE = 40  # 20 s

# Share of each condition in VPR-NuScenes (paper Table 2, train + test samples).
TABLE2_SHARE = {"day": 20225, "day_rain": 5063, "night": 1778, "night_rain": 385}

DESCRIPTIONS = [
    "Wait at intersection, peds, parked cars",
    "Straight road, buildings, trees",
    "Turn left at intersection, peds crossing",
    "Turn right, pedestrians on sidewalk",
    "Drive past shops, bus stop",
    "Intersection, traffic lights, peds",
    "Narrow street, parked cars, trees",
    "Wide road, lamp posts, buildings",
]


@dataclass
class Loop:
    """A closed vehicle path in the global frame, sampled every ~0.25 m."""

    pts: np.ndarray  # (N, 2), closed implicitly (last point connects to the first)
    s: np.ndarray  # (N + 1,) arc length at each point and at the closing point
    name: str

    @property
    def length(self) -> float:
        """Length of the closed path, m."""
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(K, 2)`` and unit headings ``(K, 2)`` at arc lengths ``s`` (wrapped)."""
        s = np.mod(s, self.length)
        closed = np.vstack([self.pts, self.pts[:1]])
        x = np.interp(s, self.s, closed[:, 0])
        y = np.interp(s, self.s, closed[:, 1])
        ahead = np.mod(s + 1.0, self.length)
        behind = np.mod(s - 1.0, self.length)
        d = np.stack([np.interp(ahead, self.s, closed[:, 0]) - np.interp(behind, self.s, closed[:, 0]),
                      np.interp(ahead, self.s, closed[:, 1]) - np.interp(behind, self.s, closed[:, 1])], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.stack([x, y], axis=1), d


def make_loop(town: Town, i0: int, j0: int, i1: int, j1: int, clockwise: bool, lane: int,
              drive_left: bool = False) -> Loop:
    """The loop around the node rectangle ``[i0, i1] × [j0, j1]`` in lane ``lane`` (0 = next to the centre)."""
    xs, ys = town.xs, town.ys
    corners = np.array([[xs[i0], ys[j0]], [xs[i1], ys[j0]], [xs[i1], ys[j1]], [xs[i0], ys[j1]]])
    streets = [town.rows[j0], town.cols[i1], town.rows[j1], town.cols[i0]]  # street of edge k -> k+1
    if clockwise:
        corners = corners[::-1]
        streets = [streets[2], streets[1], streets[0], streets[3]]
    n = len(corners)
    dirs = np.array([corners[(k + 1) % n] - corners[k] for k in range(n)], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    side = 1.0 if drive_left else -1.0  # left normal (-dy, dx) times side: right for right-hand traffic
    normals = side * np.stack([-dirs[:, 1], dirs[:, 0]], axis=1)
    offs = [(min(lane, st.lanes_per_dir - 1) + 0.5) * LANE_WIDTH for st in streets]
    pts = []
    fillet = 7.0
    for k in range(n):
        prev = (k - 1) % n
        q = corners[k] + offs[prev] * normals[prev] + offs[k] * normals[k]
        a, b = q - dirs[prev] * fillet, q + dirs[k] * fillet
        t = np.linspace(0, 1, 24)[:, None]
        pts.append((1 - t) ** 2 * a + 2 * (1 - t) * t * q + t**2 * b)  # quadratic Bézier corner
    plan = np.vstack(pts)
    world = town.warp(densify(plan, 0.25, closed=True))
    seg = np.linalg.norm(np.diff(np.vstack([world, world[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    name = f"loop[{i0}:{i1},{j0}:{j1}]{'cw' if clockwise else 'ccw'}/lane{lane}"
    return Loop(world, s, name)


@dataclass
class ScenePlan:
    """One scene: where it drives and under which condition."""

    index: int
    condition: str
    loop: Loop
    s0: float
    speed: float
    description: str
    positions: np.ndarray  # (F, 2) ego origin, global
    headings: np.ndarray  # (F, 2) unit heading


def condition_counts(n: int) -> dict[str, int]:
    """Scenes per condition in Table 2's proportions; at least three of each when ``n ≥ 12`` (one each for
    train, the validation carve and test), two when ``n ≥ 8``, one when ``n ≥ 4``.

    With two, test and the carve left Stage I one night scene to train on; three leave it two, one per night
    condition. Largest-remainder rounding keeps the order Day > Day&Rain > Night ≥ Night&Rain.
    """
    total = sum(TABLE2_SHARE.values())
    minimum = 3 if n >= 12 else (2 if n >= 8 else (1 if n >= 4 else 0))
    counts = {c: minimum for c in TABLE2_SHARE}
    rest = n - minimum * len(counts)
    if rest < 0:  # fewer than four scenes: Day first, then by share
        order = sorted(TABLE2_SHARE, key=lambda c: -TABLE2_SHARE[c])
        return {c: int(k < n) for k, c in enumerate(order)}
    quotas = {c: TABLE2_SHARE[c] / total * n for c in TABLE2_SHARE}
    deficits = {c: max(0.0, quotas[c] - minimum) for c in counts}
    dsum = sum(deficits.values()) or 1.0
    add = {c: deficits[c] / dsum * rest for c in counts}
    for c in counts:
        counts[c] += int(np.floor(add[c]))
    left = n - sum(counts.values())
    for c in sorted(counts, key=lambda c: -(add[c] - np.floor(add[c]))):
        if left <= 0:
            break
        counts[c] += 1
        left -= 1
    return counts


def plan_scenes(town: Town, n_scenes: int, seed: int, drive_left: bool = False,
                frames: int = FRAMES_PER_SCENE) -> list[ScenePlan]:
    """Plan ``n_scenes`` drives: a few loops shared by all scenes, so streets are revisited under
    every condition, in the same and in the opposite direction."""
    rng = np.random.default_rng(seed + 101)
    nx, ny = len(town.xs), len(town.ys)
    rects = [(i0, j0, i1, j1) for i0 in range(nx) for i1 in range(i0 + 1, nx)
             for j0 in range(ny) for j1 in range(j0 + 1, ny)]
    # Few, mostly small loops: the more scenes share a street, the more revisits.
    n_loops = int(np.clip(round(n_scenes / 6), 1, min(4, len(rects))))
    weights = np.array([1.0 / ((i1 - i0) * (j1 - j0)) for i0, j0, i1, j1 in rects])
    chosen = rng.choice(len(rects), size=n_loops, replace=False, p=weights / weights.sum())
    counts = condition_counts(n_scenes)
    conditions = [c for c in CONDITIONS for _ in range(counts[c])]
    conditions = [conditions[k] for k in rng.permutation(len(conditions))]
    plans = []
    for idx, cond in enumerate(conditions):
        r = rects[chosen[idx % n_loops]]
        clockwise = bool(rng.random() < 0.35)  # most drives go the same way round: revisits align
        lane = int(rng.integers(0, 2))
        loop = make_loop(town, *r, clockwise=clockwise, lane=lane, drive_left=drive_left)
        speed = float(rng.uniform(4.5, 7.5))
        # Starts cluster on a few stretches per loop so that scenes overlap.
        anchor = float(rng.choice([0.0, 0.5]) * loop.length)
        s0 = float(anchor + rng.uniform(-0.12, 0.12) * loop.length)
        t = np.arange(frames) * KEYFRAME_DT_US / 1e6
        wobble = 0.6 * np.sin(2 * np.pi * t / rng.uniform(8, 16) + rng.uniform(0, 6.3))
        s = s0 + speed * t + np.cumsum(wobble) * 0.5 * KEYFRAME_DT_US / 1e6
        pos, head = loop.at(s)
        # Every description names its condition (also day, which nuScenes leaves unsaid): no ConditionWarning.
        words = {"day": "Day, ", "night": "Night, ", "day_rain": "Rain, ", "night_rain": "Night, rain, "}[cond]
        base = DESCRIPTIONS[int(rng.integers(len(DESCRIPTIONS)))]
        desc = words + (base[0].lower() + base[1:] if words else base)
        plans.append(ScenePlan(idx, cond, loop, s0, speed, desc, pos, head))
    return plans
