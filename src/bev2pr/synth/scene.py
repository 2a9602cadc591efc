"""The town's 3-D objects (buildings, poles) as camera-facing polygons for the z-buffer (see
:mod:`bev2pr.synth.render`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bev2pr.synth.ground import LAMP_HEIGHT
from bev2pr.synth.world import (
    Box3D,
    Pole,
    Town,
)


@dataclass
class Face:
    """A planar polygon in the global frame with a flat colour and optional details drawn on top."""

    pts: np.ndarray  # (N, 3)
    color: np.ndarray  # (3,) linear albedo
    normal: np.ndarray  # (3,) outward, unit
    details: list[tuple[np.ndarray, np.ndarray, bool]]  # (quads (M, 4, 3), color, emissive at night)
    kind: str


def _wall_faces(b: Box3D) -> list[Face]:
    faces = []
    rng = np.random.default_rng(b.seed)
    fp = b.footprint
    for k in range(4):
        a, c = fp[k], fp[(k + 1) % 4]
        d = c - a
        length = float(np.linalg.norm(d))
        if length < 0.5:
            continue
        e = d / length
        normal = np.array([e[1], -e[0], 0.0])  # right of the edge: outward for a CCW footprint
        a3, c3 = np.array([a[0], a[1], 0.0]), np.array([c[0], c[1], 0.0])
        up = np.array([0.0, 0.0, b.height])
        pts = np.array([a3, c3, c3 + up, a3 + up])
        details: list[tuple[np.ndarray, np.ndarray, bool]] = []
        e3 = np.array([e[0], e[1], 0.0])
        if b.kind == "building" and b.windows:
            floors = int(b.height // b.floor_height)
            ncol = int(length // 3.0)
            first = 1 if b.band_color is not None else 0
            if ncol >= 1 and floors > first:
                pitch = length / ncol
                ww, wh = min(1.3, pitch * 0.55), 1.5
                us = (np.arange(ncol) + 0.5) * pitch
                zs = (np.arange(first, floors) + 0.45) * b.floor_height
                uu, zz = np.meshgrid(us, zs)
                uu, zz = uu.ravel(), zz.ravel()
                off = 0.02 * normal
                corners = np.stack([
                    a3 + off + e3 * (uu - ww / 2)[:, None] + np.array([0, 0, 1.0]) * (zz - wh / 2)[:, None],
                    a3 + off + e3 * (uu + ww / 2)[:, None] + np.array([0, 0, 1.0]) * (zz - wh / 2)[:, None],
                    a3 + off + e3 * (uu + ww / 2)[:, None] + np.array([0, 0, 1.0]) * (zz + wh / 2)[:, None],
                    a3 + off + e3 * (uu - ww / 2)[:, None] + np.array([0, 0, 1.0]) * (zz + wh / 2)[:, None],
                ], axis=1)
                lit = rng.random(len(corners)) < b.lit_fraction
                details.append((corners[~lit], np.asarray(b.window_color), False))
                details.append((corners[lit], np.asarray(b.window_color), True))
            if b.band_color is not None:
                band = np.array([a3 + 0.03 * normal + [0, 0, 0.4], c3 + 0.03 * normal + [0, 0, 0.4],
                                 c3 + 0.03 * normal + [0, 0, 2.9], a3 + 0.03 * normal + [0, 0, 2.9]])
                details.append((band[None], np.asarray(b.band_color), False))
        faces.append(Face(pts, np.asarray(b.color, dtype=np.float64), normal, details, b.kind))
    return faces


class SceneGeometry:
    """Static faces (building walls) and thin objects (poles, trees) prepared once per town."""

    def __init__(self, town: Town) -> None:
        self.faces: list[Face] = []
        for b in town.boxes:
            self.faces += _wall_faces(b)
        self.face_centres = np.array([f.pts.mean(axis=0) for f in self.faces]).reshape(-1, 3)
        self.poles: list[Pole] = town.poles
        self.pole_xy = np.array([p.xy for p in town.poles]).reshape(-1, 2)
        lamps = town.lamps
        self.lamps3 = np.column_stack([lamps, np.full(len(lamps), LAMP_HEIGHT)]) if len(lamps) else np.zeros((0, 3))


def clip_near(pc: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a camera-frame polygon against ``z ≥ near``."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)
