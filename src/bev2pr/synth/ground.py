"""The town's ground as a texture: asphalt, sidewalks, lots and grass, with the lane markings painted on, in mip
levels the renderer ray-casts into (see :mod:`bev2pr.synth.render`)."""
from __future__ import annotations

import cv2
import numpy as np

from bev2pr.synth.world import (
    DASH,
    GAP,
    MARKING_WIDTH,
    Town,
    densify,
    drivable_union,
)

GROUND_RES = 0.05  # m per texel of the finest ground level
LEVELS = 5  # ground mip levels: 0.05, 0.1, 0.2, 0.4, 0.8 m
LAMP_RES = 0.5  # m per texel of the street-lamp light map
LAMP_HEIGHT = 6.8


ASPHALT = (92, 92, 96)
SIDEWALK = (168, 164, 156)
LOT = (120, 122, 104)
GRASS = (84, 110, 60)
WHITE = (235, 235, 230)
YELLOW = (230, 185, 40)
CURB = (190, 188, 182)


class GroundRaster:
    """Top-down albedo of the whole town (uint8 RGB pyramid) and a paint mask, in the global frame.

    Texel ``(row i, col j)`` of level ``l`` covers global ``x ∈ [j, j+1)·r_l``, ``y ∈ [i, i+1)·r_l``
    with ``r_l = 0.05 m · 2^l``.
    """

    def __init__(self, town: Town) -> None:
        w = int(np.ceil(town.extent[0] / GROUND_RES))
        h = int(np.ceil(town.extent[1] / GROUND_RES))
        rng = np.random.default_rng(town.seed + 7)
        img = np.empty((h, w, 3), np.uint8)
        img[:] = GRASS
        paint = np.zeros((h, w), np.uint8)

        def poly(pts: np.ndarray) -> np.ndarray:
            return np.round((np.asarray(pts) / GROUND_RES - 0.5) * 16).astype(np.int32)

        def fill(target, polys, color):
            cv2.fillPoly(target, [poly(p) for p in polys], color, lineType=cv2.LINE_AA, shift=4)

        fill(img, [e.geom for e in town.layer("lot")], LOT)
        for e in town.layer("walkway"):
            cv2.fillPoly(img, [poly(e.geom)] + [poly(h) for h in e.holes], SIDEWALK, lineType=cv2.LINE_AA, shift=4)
        fill(img, [e.geom for e in town.layer("road_segment")], ASPHALT)
        # Curbs: a light band along the road edge.
        curb_px = max(1, int(round(0.2 / GROUND_RES)))
        union = drivable_union(town)
        for part in getattr(union, "geoms", [union]):
            rings = [part.exterior, *part.interiors]
            cv2.polylines(img, [poly(np.asarray(r.coords)) for r in rings], True, CURB, thickness=curb_px,
                          lineType=cv2.LINE_AA, shift=4)
        # Texture: coarse and fine noise, multiplicative.
        coarse = cv2.resize(rng.normal(0, 1, (h // 64 + 2, w // 64 + 2)).astype(np.float32), (w, h),
                            interpolation=cv2.INTER_CUBIC)
        fine_tile = rng.normal(0, 1, (256, 256)).astype(np.float32)
        fine = np.tile(fine_tile, (h // 256 + 1, w // 256 + 1))[:h, :w]
        mod = 1.0 + 0.07 * coarse + 0.06 * fine
        for c in range(3):
            img[..., c] = np.clip(img[..., c] * mod, 0, 255).astype(np.uint8)
        del coarse, fine, mod
        # Paint (drawn after the noise so markings stay crisp).
        half = MARKING_WIDTH / 2
        paint_polys_white: list[np.ndarray] = []
        paint_polys_yellow: list[np.ndarray] = []
        for e in town.layer("lane_divider"):
            paint_polys_white += _dashes(e.geom, half, DASH, GAP)
        for e in town.layer("road_divider"):
            for off in (-0.12, 0.12):
                paint_polys_yellow += _strip(e.geom, off - half * 0.8, off + half * 0.8)
        for e in town.layer("ped_crossing"):
            paint_polys_white += _zebra(e.geom)
        fill(img, paint_polys_white, WHITE)
        fill(img, paint_polys_yellow, YELLOW)
        fill(paint, paint_polys_white + paint_polys_yellow, 255)

        self.levels = [img]
        self.paint = [paint]
        for _ in range(1, LEVELS):
            self.levels.append(cv2.pyrDown(self.levels[-1]))
            self.paint.append(cv2.pyrDown(self.paint[-1]))
        self.lin_lut = np.power(np.arange(256, dtype=np.float32) / 255.0, 2.2)
        # Street-lamp light pools: Σ_l I₀ h² / (h² + d²)^{3/2}·h (point light over a floor), coarse grid.
        lw, lh = int(np.ceil(town.extent[0] / LAMP_RES)), int(np.ceil(town.extent[1] / LAMP_RES))
        light = np.zeros((lh, lw), np.float32)
        if len(town.lamps):
            yy, xx = np.mgrid[0:lh, 0:lw].astype(np.float32)
            gx, gy = (xx + 0.5) * LAMP_RES, (yy + 0.5) * LAMP_RES
            for lx, ly in town.lamps:
                x0, x1 = int(max(0, (lx - 30) / LAMP_RES)), int(min(lw, (lx + 30) / LAMP_RES))
                y0, y1 = int(max(0, (ly - 30) / LAMP_RES)), int(min(lh, (ly + 30) / LAMP_RES))
                d2 = (gx[y0:y1, x0:x1] - lx) ** 2 + (gy[y0:y1, x0:x1] - ly) ** 2
                light[y0:y1, x0:x1] += LAMP_HEIGHT**3 / (LAMP_HEIGHT**2 + d2) ** 1.5
        self.lamp_light = light

    def sample(self, gx: np.ndarray, gy: np.ndarray, footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Albedo (linear RGB float32) and paint weight at global points, filtered for a texel footprint (m)."""
        level = np.clip(np.round(np.log2(np.maximum(footprint, 1e-6) / GROUND_RES)), 0, LEVELS - 1).astype(np.int8)
        out = np.zeros(gx.shape + (3,), np.float32)
        paint = np.zeros(gx.shape, np.float32)
        for lv in range(LEVELS):
            sel = level == lv
            if not sel.any():
                continue
            r = GROUND_RES * 2**lv
            mx, my = gx[sel] / r - 0.5, gy[sel] / r - 0.5
            out[sel] = self.lin_lut[_remap_points(self.levels[lv], mx, my, GRASS)]
            paint[sel] = _remap_points(self.paint[lv], mx, my, 0) / 255.0
        return out, paint

    def lamps_at(self, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Street-lamp light ``(n,)`` float32 (1 right under a lone lamp) at global points ``gx``, ``gy`` ``(n,)``, m;
        bilinear, 0 off the town."""
        return _remap_points(self.lamp_light, gx / LAMP_RES - 0.5, gy / LAMP_RES - 0.5, 0)


def _remap_points(src: np.ndarray, mx: np.ndarray, my: np.ndarray, border) -> np.ndarray:
    """``cv2.remap`` at arbitrary many points (remap needs maps of < 32767 rows and columns)."""
    n = mx.size
    cols = 2048
    rows = -(-n // cols)
    pad = rows * cols - n
    mx2 = np.pad(mx.astype(np.float32).ravel(), (0, pad), constant_values=-10).reshape(rows, cols)
    my2 = np.pad(my.astype(np.float32).ravel(), (0, pad), constant_values=-10).reshape(rows, cols)
    out = cv2.remap(src, mx2, my2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out.reshape((rows * cols,) + src.shape[2:])[:n]


def _normals(line: np.ndarray) -> np.ndarray:
    d = np.gradient(line, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return np.stack([-d[:, 1], d[:, 0]], axis=1)


def _strip(line: np.ndarray, off0: float, off1: float) -> list[np.ndarray]:
    """A band between two lateral offsets of a polyline (global frame)."""
    n = _normals(line)
    return [np.vstack([line + off0 * n, (line + off1 * n)[::-1]])]


def _dashes(line: np.ndarray, half: float, dash: float, gap: float) -> list[np.ndarray]:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    start = 0.0
    while start < s[-1]:
        end = min(start + dash, s[-1])
        ts = np.linspace(start, end, max(2, int(np.ceil((end - start) / 0.5)) + 1))
        pts = np.stack([np.interp(ts, s, line[:, 0]), np.interp(ts, s, line[:, 1])], axis=1)
        out += _strip(pts, -half, half)
        start += dash + gap
    return out


def _zebra(poly: np.ndarray, stripe: float = 0.5, gap: float = 0.6) -> list[np.ndarray]:
    """Stripes of a crossing polygon, parallel to the street (its longer axis spans the road)."""
    # The crossing is a densified rectangle: recover its corners from the minimum-area rectangle.
    rect_ = cv2.minAreaRect(poly.astype(np.float32))
    (cx, cy), (w, h), ang = rect_
    a = np.deg2rad(ang)
    ex, ey = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    if w < h:  # make ex span the road (long side)
        ex, ey, w, h = ey, -ex, h, w
    out = []
    centre = np.array([cx, cy])
    pos = -w / 2 + 0.3
    while pos + stripe <= w / 2 - 0.2:
        p0 = centre + ex * pos
        corners = np.array([p0 - ey * h / 2, p0 + ex * stripe - ey * h / 2, p0 + ex * stripe + ey * h / 2,
                            p0 + ey * h / 2])
        out.append(densify(corners, 0.5, closed=True))
        pos += stripe + gap
    return out
