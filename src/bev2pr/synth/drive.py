"""Scenes: ~20 s drives at 2 Hz keyframes along loops of the town that revisit the same streets.

A loop is the boundary of a rectangle of blocks, driven in either direction in one of the lanes on
the traffic side; corners are rounded. Positions are the ego-vehicle origin (rear axle) on the ground.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bev2pr.protocol import CONDITIONS
from bev2pr.synth.config import SCENES_PER_ASKED_CONDITION, check_conditions, is_count_mix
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
        return _along(np.vstack([self.pts, self.pts[:1]]), self.s, s, np.mod(s + 1.0, self.length),
                      np.mod(s - 1.0, self.length))


@dataclass
class Route:
    """An open vehicle path in the global frame, sampled every ~0.25 m: a drive from one place to another."""

    pts: np.ndarray  # (N, 2)
    s: np.ndarray  # (N,) arc length at each point

    @property
    def length(self) -> float:
        """Length of the path, m."""
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(K, 2)`` and unit headings ``(K, 2)`` at arc lengths ``s`` (clipped to the path)."""
        s = np.clip(s, 0.0, self.length)
        return _along(self.pts, self.s, s, np.minimum(s + 1.0, self.length), np.maximum(s - 1.0, 0.0))


def _along(pts: np.ndarray, table: np.ndarray, s: np.ndarray, ahead: np.ndarray,
           behind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(K, 2)`` of the polyline ``pts`` at arc lengths ``s`` (``table``: the arc length of each point) and
    unit headings ``(K, 2)`` along the chord from ``behind`` to ``ahead``."""
    x = np.interp(s, table, pts[:, 0])
    y = np.interp(s, table, pts[:, 1])
    d = np.stack([np.interp(ahead, table, pts[:, 0]) - np.interp(behind, table, pts[:, 0]),
                  np.interp(ahead, table, pts[:, 1]) - np.interp(behind, table, pts[:, 1])], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.stack([x, y], axis=1), d


FILLET_M = 7.0  # corners are rounded over this many metres on each side
LANE_CHANGE_M = 10.0  # a lane change on a straight runs over twice this


def _street_between(town: Town, a: tuple[int, int], b: tuple[int, int]):
    """The street from grid node ``a`` to ``b`` (``(i, j)``: column street i, row street j), one row or column."""
    if a[1] == b[1]:
        return town.rows[a[1]]
    if a[0] == b[0]:
        return town.cols[a[0]]
    raise ValueError(f"grid nodes {a} and {b} are not on one street")


def lane_plan(town: Town, nodes: list[tuple[int, int]], lanes: list[int], drive_left: bool = False,
              closed: bool = False) -> np.ndarray:
    """Plan-frame points of a drive through grid ``nodes`` (``(i, j)``), edge ``k`` (node k → k + 1, and the last
    back to the first when ``closed``) in lane ``lanes[k]`` (0 = next to the centre; a street's lanes cap it) on
    the traffic side. Turns are quadratic Bézier corners over :data:`FILLET_M`; a lane change on a straight runs
    over ``2 ×`` :data:`LANE_CHANGE_M`. Densify and warp the points for the global frame."""
    corners = np.array([[town.xs[i], town.ys[j]] for i, j in nodes], dtype=np.float64)
    n = len(corners)
    m = n if closed else n - 1
    streets = [_street_between(town, nodes[k], nodes[(k + 1) % n]) for k in range(m)]
    dirs = np.array([corners[(k + 1) % n] - corners[k] for k in range(m)], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    side = 1.0 if drive_left else -1.0  # left normal (-dy, dx) times side: right for right-hand traffic
    normals = side * np.stack([-dirs[:, 1], dirs[:, 0]], axis=1)
    offs = [(min(lane, st.lanes_per_dir - 1) + 0.5) * LANE_WIDTH for lane, st in zip(lanes, streets)]
    pts = []
    for k in range(n):
        if not closed and k in (0, n - 1):
            e = 0 if k == 0 else m - 1
            pts.append((corners[k] + offs[e] * normals[e])[None])
            continue
        prev = (k - 1) % m
        if dirs[prev] @ dirs[k] > 0.99:  # straight on through the intersection
            if offs[prev] == offs[k]:
                pts.append((corners[k] + offs[k] * normals[k])[None])
            else:
                pts.append(np.stack([corners[k] - LANE_CHANGE_M * dirs[k] + offs[prev] * normals[prev],
                                     corners[k] + LANE_CHANGE_M * dirs[k] + offs[k] * normals[k]]))
            continue
        q = corners[k] + offs[prev] * normals[prev] + offs[k] * normals[k]
        a, b = q - dirs[prev] * FILLET_M, q + dirs[k] * FILLET_M
        t = np.linspace(0, 1, 24)[:, None]
        pts.append((1 - t) ** 2 * a + 2 * (1 - t) * t * q + t**2 * b)  # quadratic Bézier corner
    return np.vstack(pts)


def make_loop(town: Town, i0: int, j0: int, i1: int, j1: int, clockwise: bool, lane: int,
              drive_left: bool = False) -> Loop:
    """The loop around the node rectangle ``[i0, i1] × [j0, j1]`` in lane ``lane`` (0 = next to the centre)."""
    nodes = [(i0, j0), (i1, j0), (i1, j1), (i0, j1)]
    if clockwise:
        nodes = nodes[::-1]
    plan = lane_plan(town, nodes, [lane] * 4, drive_left, closed=True)
    world = town.warp(densify(plan, 0.25, closed=True))
    seg = np.linalg.norm(np.diff(np.vstack([world, world[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    name = f"loop[{i0}:{i1},{j0}:{j1}]{'cw' if clockwise else 'ccw'}/lane{lane}"
    return Loop(world, s, name)


def route_through(town: Town, nodes: list[tuple[int, int]], lanes: list[int], drive_left: bool = False) -> Route:
    """The open :class:`Route` of :func:`lane_plan` through ``nodes``, in the global frame."""
    world = town.warp(densify(lane_plan(town, nodes, lanes, drive_left), 0.25))
    seg = np.linalg.norm(np.diff(world, axis=0), axis=1)
    return Route(world, np.concatenate([[0.0], np.cumsum(seg)]))


def _onward(town: Town, prev: tuple[int, int], node: tuple[int, int]) -> list[tuple[int, int]]:
    """Grid neighbours of ``node`` a car arriving from ``prev`` may drive to: any but back (no U-turns)."""
    i, j = node
    out = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
           if 0 <= i + di < len(town.xs) and 0 <= j + dj < len(town.ys)]
    return [n for n in out if n != prev]


def _edge_length(town: Town, a: tuple[int, int], b: tuple[int, int]) -> float:
    return float(abs(town.xs[a[0]] - town.xs[b[0]]) + abs(town.ys[a[1]] - town.ys[b[1]]))


def _walk(town: Town, nodes: list[tuple[int, int]], length_m: float, rng: np.random.Generator) -> None:
    """Extend ``nodes`` (≥ 2) by a random drive until the whole drive is ``length_m`` long (grid lengths, plan
    frame): straight on twice as likely as a turn, never back."""
    done = sum(_edge_length(town, a, b) for a, b in zip(nodes[:-1], nodes[1:]))
    while done < length_m:
        prev, node = nodes[-2], nodes[-1]
        options = _onward(town, prev, node)
        ahead = (2 * node[0] - prev[0], 2 * node[1] - prev[1])
        w = np.array([2.0 if o == ahead else 1.0 for o in options])
        nodes.append(options[int(rng.choice(len(options), p=w / w.sum()))])
        done += _edge_length(town, node, nodes[-1])


def _path_to_edge(town: Town, start: tuple[tuple[int, int], tuple[int, int]],
                  target: tuple[tuple[int, int], tuple[int, int]]) -> list[tuple[int, int]]:
    """The fewest-edge drive (no U-turns) from the directed edge ``start`` (prev, node) onto the directed edge
    ``target`` (a, b): the nodes driven after ``start``'s node, ``b`` last. Breadth first over directed edges."""
    parent: dict = {start: None}
    queue = [start]
    for state in queue:  # a target is taken when first reached: breadth first, so by the fewest edges
        for nxt in _onward(town, *state):
            edge = (state[1], nxt)
            if edge == target:  # start itself too, by a loop
                path = [nxt]
                while state != start:
                    path.append(state[1])
                    state = parent[state]
                return path[::-1]
            if edge not in parent:
                parent[edge] = state
                queue.append(edge)
    raise ValueError("no drive without U-turns leads back onto the earlier path")


def plan_revisiting_route(town: Town, rng: np.random.Generator, first_m: float, total_m: float,
                          drive_left: bool = False) -> Route:
    """A long drive that comes back over its own path, ``total_m`` long or a little more.

    First a tour of at least ``first_m`` (grid lengths; the route's own length is within a few metres of it): a
    random drive that, once half of ``first_m`` is driven and the shortest way back (no U-turns) would complete
    it, takes that way onto its own first edge. Then the tour again and again, the same way round, each time in
    the other lane where the street has two: a loop closure at the tour's end, and every later place seen before.
    """
    i = int(rng.integers(0, len(town.xs) - 1))
    j = int(rng.integers(0, len(town.ys)))
    nodes = [(i, j), (i + 1, j)] if rng.random() < 0.5 else [(i + 1, j), (i, j)]
    _walk(town, nodes, 0.5 * first_m, rng)
    while True:
        way_back = _path_to_edge(town, (nodes[-2], nodes[-1]), (nodes[0], nodes[1]))
        done = sum(_edge_length(town, a, b) for a, b in zip(nodes[:-1], nodes[1:]))
        if done + sum(_edge_length(town, a, b) for a, b in zip([nodes[-1], *way_back[:-1]], way_back)) >= first_m:
            break
        _walk(town, nodes, done + 1.0, rng)  # one more random edge
    tour = nodes[1:] + way_back[:-1]  # the tour's nodes after its first, back to its first edge's end
    nodes += way_back[:-1]
    lane = int(rng.integers(0, 2))
    lanes = [lane] * (len(nodes) - 1)
    while True:
        route = route_through(town, nodes, lanes, drive_left)
        if route.length >= total_m:
            return route
        lane = 1 - lane
        nodes += tour
        lanes += [lane] * len(tour)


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


def condition_counts(n: int, mix: Mapping[str, float | int] | None = None) -> dict[str, int]:
    """Scenes per condition (every name of :data:`~bev2pr.protocol.CONDITIONS`, in that order) of an ``n``-scene town.

    ``mix`` ``None``: Table 2's proportions, at least three of each when ``n ≥ 12`` (one each for train, the
    validation carve and test), two when ``n ≥ 8``, one when ``n ≥ 4``. With two, test and the carve left Stage I
    one night scene to train on; three leave it two, one per night condition.

    ``mix`` (``bev2pr synth --conditions``, checked by :func:`~bev2pr.synth.config.check_conditions`): scene
    counts are taken as they are; shares give each asked condition (share above 0) three scenes and the rest in
    proportion. Largest-remainder rounding keeps the order of the shares.
    """
    if mix is None:
        minimum = 3 if n >= 12 else (2 if n >= 8 else (1 if n >= 4 else 0))
        return {c: _allot(n, TABLE2_SHARE, minimum).get(c, 0) for c in CONDITIONS}
    check_conditions(mix, n)
    if is_count_mix(mix):
        return {c: int(mix.get(c, 0)) for c in CONDITIONS}
    asked = {c: float(v) for c, v in mix.items() if v > 0}
    return {c: _allot(n, asked, SCENES_PER_ASKED_CONDITION).get(c, 0) for c in CONDITIONS}


def _allot(n: int, shares: Mapping[str, float], minimum: int) -> dict[str, int]:
    """``n`` scenes over ``shares``' names: ``minimum`` each, the rest by their shortfall from their share of ``n``
    (largest remainder; ties go to the earlier name)."""
    total = sum(shares.values())
    counts = {c: minimum for c in shares}
    rest = n - minimum * len(counts)
    quotas = {c: shares[c] / total * n for c in shares}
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
                frames: int = FRAMES_PER_SCENE, conditions: Mapping[str, float | int] | None = None
                ) -> list[ScenePlan]:
    """Plan ``n_scenes`` drives: a few loops shared by all scenes, so streets are revisited under
    every condition, in the same and in the opposite direction. ``conditions``: the mix of
    :func:`condition_counts` (``None``: Table 2's)."""
    rng = np.random.default_rng(seed + 101)
    nx, ny = len(town.xs), len(town.ys)
    rects = [(i0, j0, i1, j1) for i0 in range(nx) for i1 in range(i0 + 1, nx)
             for j0 in range(ny) for j1 in range(j0 + 1, ny)]
    # Few, mostly small loops: the more scenes share a street, the more revisits.
    n_loops = int(np.clip(round(n_scenes / 6), 1, min(4, len(rects))))
    weights = np.array([1.0 / ((i1 - i0) * (j1 - j0)) for i0, j0, i1, j1 in rects])
    chosen = rng.choice(len(rects), size=n_loops, replace=False, p=weights / weights.sum())
    counts = condition_counts(n_scenes, conditions)
    scene_conditions = [c for c in CONDITIONS for _ in range(counts[c])]
    scene_conditions = [scene_conditions[k] for k in rng.permutation(len(scene_conditions))]
    plans = []
    for idx, cond in enumerate(scene_conditions):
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
