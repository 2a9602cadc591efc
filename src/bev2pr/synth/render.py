"""A pinhole renderer of the town: textured ground by ray casting, z-buffered 3-D objects, four conditions.

Frames: the camera frame is OpenCV's (x right, y down, z along the optical axis); pixel centres lie
at integer ``(u, v)``, so ``u = fx·x/z + cx`` is the column of the pixel whose centre the point hits.
The same convention is what nuScenes' ``camera_intrinsic`` and ``view_points`` use.
Colours are linear RGB in ``[0, 1]`` until the final gamma.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bev2pr.errors import Bev2prError
from bev2pr.protocol import CONDITIONS
from bev2pr.synth.ground import GroundRaster
from bev2pr.synth.scene import SceneGeometry, clip_near
from bev2pr.synth.world import (
    Town,
)


@dataclass
class Camera:
    """Pinhole camera. ``R`` rotates camera-frame vectors into the global frame; ``t`` is its global position."""

    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) global <- camera
    t: np.ndarray  # (3,)
    width: int
    height: int

    def to_camera(self, pts: np.ndarray) -> np.ndarray:
        """Global ``(N, 3)`` → camera frame ``(N, 3)``."""
        return (np.asarray(pts, dtype=np.float64) - self.t) @ self.R

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global ``(N, 3)`` → pixel ``(N, 2)`` and camera depth ``z`` ``(N,)``."""
        pc = self.to_camera(pts)
        z = pc[:, 2]
        uvw = pc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, z


def _srgb_to_linear(c):
    return np.power(np.asarray(c, dtype=np.float32), 2.2)


_GAMMA_LUT = (np.power(np.linspace(0.0, 1.0, 4096), 1 / 2.2) * 255.0 + 0.5).astype(np.uint8)


def to_uint8(img: np.ndarray) -> np.ndarray:
    """Linear float RGB → gamma-encoded uint8 RGB."""
    idx = np.clip(img * 4095.0, 0, 4095).astype(np.int32)
    return _GAMMA_LUT[idx]


# ---------------------------------------------------------------------------------------------------------
# The renderer
# ---------------------------------------------------------------------------------------------------------


@dataclass
class Lighting:
    """How a condition lights the scene: ambient, sun, headlight and street-lamp strengths, sun direction,
    sky and fog colours (linear RGB), fog e-folding distance (m), and the night and rain flags."""

    ambient: float
    sun: float
    sun_dir: np.ndarray
    headlights: float
    lamps: float
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    fog_color: np.ndarray
    fog_dist: float
    night: bool
    rain: bool


def lighting_for(condition: str, sun_dir: np.ndarray) -> Lighting:
    """The :class:`Lighting` of ``condition`` (one of ``CONDITIONS``), with the sun along ``sun_dir``."""
    if condition not in CONDITIONS:
        raise Bev2prError(f"unknown condition {condition!r}; valid: {', '.join(CONDITIONS)}")
    night = condition.startswith("night")
    rain = condition.endswith("rain")
    if not night and not rain:
        return Lighting(0.45, 0.65, sun_dir, 0.0, 0.0, _srgb_to_linear((0.45, 0.62, 0.88)),
                        _srgb_to_linear((0.80, 0.86, 0.93)), _srgb_to_linear((0.78, 0.84, 0.92)), 900.0, False, False)
    if not night:
        return Lighting(0.55, 0.12, sun_dir, 0.0, 0.0, _srgb_to_linear((0.55, 0.57, 0.60)),
                        _srgb_to_linear((0.70, 0.71, 0.73)), _srgb_to_linear((0.66, 0.67, 0.69)), 160.0, False, True)
    base = (0.015, 0.018, 0.03)
    return Lighting(0.006, 0.0, sun_dir, 1.0, 1.0 if not rain else 0.8, _srgb_to_linear(base),
                    _srgb_to_linear((0.06, 0.05, 0.045) if not rain else (0.09, 0.08, 0.07)),
                    _srgb_to_linear((0.035, 0.03, 0.028) if not rain else (0.06, 0.055, 0.05)),
                    260.0 if not rain else 110.0, True, rain)


class Renderer:
    """Renders a town from a :class:`Camera` under one of :data:`CONDITIONS`."""

    def __init__(self, town: Town) -> None:
        self.town = town
        self.ground = GroundRaster(town)
        self.geometry = SceneGeometry(town)
        rng = np.random.default_rng(town.seed + 11)
        az = rng.uniform(0, 2 * np.pi)
        el = np.deg2rad(40.0)
        self.sun_dir = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        self._rays: dict[tuple, np.ndarray] = {}

    def _camera_rays(self, cam: Camera) -> np.ndarray:
        key = (cam.width, cam.height, *np.round(cam.K.ravel(), 6))
        if key not in self._rays:
            u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
            pix = np.stack([u, v, np.ones_like(u)], axis=-1)
            self._rays[key] = pix @ np.linalg.inv(cam.K).T  # z component = 1
        return self._rays[key]

    def render(self, cam: Camera, condition: str = "day", seed: int = 0, heading: np.ndarray | None = None,
               clean: bool = False) -> np.ndarray:
        """Render one ``(H, W, 3)`` uint8 RGB image.

        Args:
            cam: the camera (global frame).
            condition: one of ``day``, ``night``, ``day_rain``, ``night_rain``.
            seed: seeds the per-image effects (noise, droplets, streaks).
            heading: unit vector of the vehicle heading (global xy) for the headlight cone; defaults to
                the camera's optical axis on the ground.
            clean: skip sensor noise, droplets and streaks (for geometry tests).
        """
        L = lighting_for(condition, self.sun_dir)
        rng = np.random.default_rng(seed)
        H, W = cam.height, cam.width
        rays_c = self._camera_rays(cam)
        rays_w = rays_c @ cam.R.T
        fwd = cam.R[:, 2]
        if heading is None:
            heading = fwd[:2] / (np.linalg.norm(fwd[:2]) + 1e-12)
        img = np.empty((H, W, 3), np.float32)
        zbuf = np.full((H, W), np.inf, np.float32)
        # Sky: gradient from the horizon up.
        elev = rays_w[..., 2] / np.linalg.norm(rays_w, axis=-1)
        tsky = np.clip(elev / 0.5, 0, 1)[..., None].astype(np.float32)
        img[:] = (L.sky_horizon * (1 - tsky) + L.sky_top * tsky).astype(np.float32)
        # Ground: ray / plane z = 0.
        dz = rays_w[..., 2]
        hit = dz < -1e-6
        lam = np.where(hit, -cam.t[2] / np.where(hit, dz, -1.0), np.inf)
        hit &= lam < 600.0
        ground = np.zeros((H, W), bool)
        if hit.any():
            gx = cam.t[0] + lam[hit] * rays_w[..., 0][hit]
            gy = cam.t[1] + lam[hit] * rays_w[..., 1][hit]
            rng_m = lam[hit] * np.linalg.norm(rays_w[hit], axis=-1)
            grazing = np.abs(dz[hit]) / np.linalg.norm(rays_w[hit], axis=-1)
            fx = cam.K[0, 0]
            footprint = rng_m / fx / np.sqrt(np.maximum(grazing, 0.02))
            albedo, paint = self.ground.sample(gx, gy, footprint)
            light = np.full(gx.shape, L.ambient + L.sun * max(0.0, self.sun_dir[2]), np.float32)
            if L.night:
                rel_x, rel_y = gx - cam.t[0], gy - cam.t[1]
                f = rel_x * heading[0] + rel_y * heading[1]
                side = -rel_x * heading[1] + rel_y * heading[0]
                ang = np.arctan2(np.abs(side), np.maximum(f, 1e-3))
                head = 1.6 * np.exp(-((ang / 0.38) ** 2)) / (1.0 + (f / 14.0) ** 2) * np.clip((f - 1.0) / 2.0, 0, 1)
                head = head.astype(np.float32) * L.headlights
                light = light + head + L.lamps * 0.12 * self.ground.lamps_at(gx, gy)
                # Retroreflective paint: markings near the car stay visible at night.
                albedo = albedo * (1.0 + (2.5 * head * paint)[:, None])
            if L.rain:
                albedo = albedo * (1.0 - 0.35 * (1.0 - paint))[:, None]  # wet asphalt is darker
            img[hit] = albedo * light[:, None]
            zbuf[hit] = lam[hit]
            ground[hit] = True
        self._draw_objects(img, zbuf, ground, cam, L, heading, rays_c)
        if L.night:
            self._draw_glows(img, zbuf, cam, L)
        # Distance fog.
        with np.errstate(invalid="ignore"):
            fog = (1.0 - np.exp(-np.minimum(zbuf, 5000.0) / L.fog_dist)).astype(np.float32)[..., None]
        fog[~np.isfinite(zbuf)] = 0.0 if not L.rain else 0.6
        img = img * (1 - fog) + L.fog_color.astype(np.float32) * fog
        if L.rain:
            img = self._rain(img, ground, cam, rng, clean)
        if L.night and not clean:
            img = cv2.GaussianBlur(img, (0, 0), 0.6 * W / 800)
            img = img + rng.normal(0, 0.006, img.shape).astype(np.float32) * (0.5 + np.sqrt(np.maximum(img, 0)))
        elif not clean:
            img = img + rng.normal(0, 0.003, img.shape).astype(np.float32)
        return to_uint8(img)

    # --- objects ---------------------------------------------------------------------------------------
    def _face_light(self, centre: np.ndarray, normal: np.ndarray, cam: Camera, L: Lighting,
                    heading: np.ndarray) -> float:
        light = L.ambient + L.sun * max(0.0, float(normal @ L.sun_dir))
        if L.night:
            rel = centre - cam.t
            f = rel[0] * heading[0] + rel[1] * heading[1]
            side = -rel[0] * heading[1] + rel[1] * heading[0]
            if f > 1.0:
                ang = np.arctan2(abs(side), f)
                facing = max(0.0, -float(normal @ (rel / (np.linalg.norm(rel) + 1e-9))))
                light += 0.6 * np.exp(-((ang / 0.35) ** 2)) / (1.0 + (f / 10.0) ** 2) * (0.3 + 0.7 * facing)
            lamps = self.geometry.lamps3
            if len(lamps):
                d2 = np.sum((lamps - centre) ** 2, axis=1)
                light += L.lamps * 0.08 * float(np.sum(16.0 / (16.0 + d2[d2 < 900.0])))
        return light

    def _draw_objects(self, img, zbuf, ground, cam: Camera, L: Lighting, heading, rays_c) -> None:
        geo = self.geometry
        near = 0.3
        max_dist = 180.0
        items: list[tuple[np.ndarray, np.ndarray, list, np.ndarray | None]] = []
        if len(geo.faces):
            rel = geo.face_centres - cam.t
            dist = np.linalg.norm(rel, axis=1)
            cand = np.nonzero(dist < max_dist + 30)[0]
            for k in cand:
                f = geo.faces[k]
                if float(f.normal @ (cam.t - geo.face_centres[k])) <= 0:
                    continue  # back face
                light = self._face_light(geo.face_centres[k], f.normal, cam, L, heading)
                items.append((f.pts, f.color * light, light, f.details, f.normal))
        # Thin objects as camera-facing billboards.
        if len(geo.poles):
            rel = geo.pole_xy - cam.t[:2]
            dist = np.linalg.norm(rel, axis=1)
            for k in np.nonzero(dist < max_dist)[0]:
                p = geo.poles[k]
                d = rel[k] / (dist[k] + 1e-9)
                side = np.array([-d[1], d[0], 0.0])
                base = np.array([p.xy[0], p.xy[1], 0.0])
                top_h = p.height if p.kind != "tree" else p.height * 0.75
                quad = np.array([base - side * p.radius, base + side * p.radius,
                                 base + side * p.radius + [0, 0, top_h], base - side * p.radius + [0, 0, top_h]])
                normal = np.array([-d[0], -d[1], 0.0])
                centre = base + [0, 0, top_h / 2]
                items.append((quad, np.asarray(p.color) * self._face_light(centre, normal, cam, L, heading),
                              1.0, [], normal))
                if p.kind == "tree":
                    c = base + [0, 0, p.height]
                    items.append(("sphere", c, p.head_radius,
                                  np.asarray(p.head_color) * self._face_light(c, normal, cam, L, heading)))
                elif p.kind == "sign":
                    r = p.head_radius
                    c = base + [0, 0, p.height]
                    plate = np.array([c - side * r - [0, 0, r], c + side * r - [0, 0, r],
                                      c + side * r + [0, 0, r], c - side * r + [0, 0, r]]) - normal * 0.03
                    items.append((plate, np.asarray(p.head_color) * self._face_light(c, normal, cam, L, heading)
                                  * (1.0 if not L.night else 1.6), 1.0, [], normal))
                elif p.kind == "lamp":
                    c = base + [0, 0, p.height]
                    col = np.asarray(p.head_color) * (3.0 if L.night else 0.6)
                    items.append(("sphere", c, p.head_radius, col))
        for item in items:
            if isinstance(item[0], str):
                self._draw_sphere(img, zbuf, ground, cam, item[1], item[2], item[3])
            else:
                pts, color, light, details, normal = item
                self._draw_polygon(img, zbuf, ground, cam, pts, color, light, details, normal, L, rays_c, near)

    def _draw_polygon(self, img, zbuf, ground, cam: Camera, pts, color, light, details, normal, L, rays_c,
                      near) -> None:
        """Z-buffered fill of one planar polygon (global ``pts`` (N, 3)) with its details (windows, bands)."""
        H, W = cam.height, cam.width
        pc = cam.to_camera(pts)
        if (pc[:, 2] < near).all():
            return
        if (pc[:, 2] < near).any():
            pc = clip_near(pc, near)
            if len(pc) < 3:
                return
        uv = pc[:, :2] / pc[:, 2:3] * [cam.K[0, 0], cam.K[1, 1]] + [cam.K[0, 2], cam.K[1, 2]]
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if x1 <= x0 or y1 <= y0:
            return
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(mask, [np.round((uv - [x0, y0]) * 16).astype(np.int32)], 1, shift=4)
        if not mask.any():
            return
        # Exact depth on the polygon's plane: z = (n·p0) / (n·r) with r the pixel's ray (r_z = 1).
        n_c = normal @ cam.R  # camera-frame normal
        d = float(n_c @ pc[0])
        r = rays_c[y0:y1, x0:x1]
        denom = r @ n_c
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(np.abs(denom) > 1e-9, d / denom, np.inf).astype(np.float32)
        sel = (mask > 0) & (z < zbuf[y0:y1, x0:x1]) & (z > 0)
        if not sel.any():
            return
        patch = np.empty((y1 - y0, x1 - x0, 3), np.float32)
        patch[:] = color
        for quads, dcolor, emissive in details:
            if len(quads) == 0 or (x1 - x0) * (y1 - y0) < 40:
                continue
            qc = cam.to_camera(quads.reshape(-1, 3)).reshape(-1, 4, 3)
            keep = (qc[:, :, 2] > near).all(axis=1)
            if not keep.any():
                continue
            qc = qc[keep]
            quv = qc[..., :2] / qc[..., 2:3] * [cam.K[0, 0], cam.K[1, 1]] + [cam.K[0, 2], cam.K[1, 2]]
            if emissive and L.night:
                c = np.array([1.0, 0.78, 0.45]) * 0.9
            else:
                c = np.asarray(dcolor) * light
            cv2.fillPoly(patch, list(np.round((quv - [x0, y0]) * 16).astype(np.int32)), tuple(float(v) for v in c),
                         shift=4)
        img[y0:y1, x0:x1][sel] = patch[sel]
        zbuf[y0:y1, x0:x1][sel] = z[sel]
        ground[y0:y1, x0:x1][sel] = False

    def _draw_sphere(self, img, zbuf, ground, cam: Camera, centre, radius, color) -> None:
        H, W = cam.height, cam.width
        pc = cam.to_camera(centre[None])[0]
        if pc[2] <= radius + 0.3:
            return
        u = cam.K[0, 0] * pc[0] / pc[2] + cam.K[0, 2]
        v = cam.K[1, 1] * pc[1] / pc[2] + cam.K[1, 2]
        r = cam.K[0, 0] * radius / pc[2]
        x0, y0 = int(max(0, np.floor(u - r))), int(max(0, np.floor(v - r)))
        x1, y1 = int(min(W, np.ceil(u + r) + 1)), int(min(H, np.ceil(v + r) + 1))
        if x1 <= x0 or y1 <= y0:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        q = ((xx - u) ** 2 + (yy - v) ** 2) / max(r * r, 1e-9)
        inside = q <= 1.0
        zs = (pc[2] - radius * np.sqrt(np.clip(1 - q, 0, 1))).astype(np.float32)
        sel = inside & (zs < zbuf[y0:y1, x0:x1])
        if not sel.any():
            return
        # Shade: brighter at the top, a little texture from the ray position.
        shade = (0.75 + 0.35 * np.clip((v - yy) / max(r, 1e-6), -1, 1)).astype(np.float32)
        tex = 0.9 + 0.2 * np.sin(xx * 1.7 / max(r / 8, 0.5)) * np.cos(yy * 1.3 / max(r / 8, 0.5))
        patch = np.asarray(color, np.float32)[None, None, :] * (shade * tex)[..., None]
        img[y0:y1, x0:x1][sel] = patch[sel]
        zbuf[y0:y1, x0:x1][sel] = zs[sel]
        ground[y0:y1, x0:x1][sel] = False

    def _draw_glows(self, img, zbuf, cam: Camera, L: Lighting) -> None:
        lamps = self.geometry.lamps3
        if not len(lamps):
            return
        uv, z = cam.project(lamps)
        H, W = cam.height, cam.width
        glow = np.zeros((H, W), np.float32)
        for (u, v), zz in zip(uv, z):
            if zz < 1.0 or zz > 200 or not (-50 <= u < W + 50 and -50 <= v < H + 50):
                continue
            r = max(2.0, cam.K[0, 0] * 1.2 / zz)
            cv2.circle(glow, (int(round(u)), int(round(v))), int(round(r)), 1.0, -1, lineType=cv2.LINE_AA)
        if glow.any():
            glow = cv2.GaussianBlur(glow, (0, 0), 3.0 * W / 800) * (1.6 if L.rain else 1.0)
            img += glow[..., None] * np.array([1.0, 0.8, 0.5], np.float32)

    # --- rain -----------------------------------------------------------------------------------------
    def _rain(self, img, ground, cam: Camera, rng, clean: bool) -> np.ndarray:
        H, W = cam.height, cam.width
        s = W / 800.0
        # Wet sheen: mirror the scene about the horizon onto the ground, blurred along the vertical.
        fwd = cam.R[:, 2]
        pitch = np.arcsin(np.clip(-fwd[2], -1, 1))
        v_h = cam.K[1, 2] - cam.K[1, 1] * np.tan(pitch)
        rows = np.arange(H, dtype=np.float32)
        src = np.clip(2 * v_h - rows, 0, H - 1)
        mapy = np.repeat(src[:, None], W, axis=1).astype(np.float32)
        mapx = np.repeat(np.arange(W, dtype=np.float32)[None], H, axis=0)
        refl = cv2.remap(img, mapx, mapy, cv2.INTER_LINEAR)
        refl = cv2.GaussianBlur(refl, (0, 0), sigmaX=1.5 * s, sigmaY=6.0 * s)
        k = (ground.astype(np.float32) * 0.35)[..., None]
        img = img * (1 - k) + refl * k
        # Lower contrast and blur.
        mean = img.mean(axis=(0, 1), keepdims=True)
        img = mean + 0.78 * (img - mean)
        img = cv2.GaussianBlur(img, (0, 0), 1.1 * s)
        if clean:
            return img
        # Streaks.
        streaks = np.zeros((H, W), np.float32)
        for _ in range(int(120 * s)):
            x, y = rng.uniform(0, W), rng.uniform(0, H)
            ln = rng.uniform(8, 26) * s
            cv2.line(streaks, (int(x), int(y)), (int(x + 0.25 * ln), int(y + ln)), 1.0, 1, cv2.LINE_AA)
        img = img + 0.05 * cv2.GaussianBlur(streaks, (0, 0), 0.6)[..., None]
        # Droplets on the lens: each is a small inverting lens over a blurred image.
        blurred = cv2.GaussianBlur(img, (0, 0), 2.5 * s)
        mapx = np.repeat(np.arange(W, dtype=np.float32)[None], H, axis=0)
        mapy = np.repeat(np.arange(H, dtype=np.float32)[:, None], W, axis=1)
        use = np.zeros((H, W), bool)
        for _ in range(int(rng.integers(18, 40))):
            cx, cy, r = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(3, 13) * s
            x0, x1 = int(max(0, cx - r)), int(min(W, cx + r + 1))
            y0, y1 = int(max(0, cy - r)), int(min(H, cy + r + 1))
            if x1 <= x0 or y1 <= y0:
                continue
            yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
            inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
            mapx[y0:y1, x0:x1][inside] = np.clip(cx - (xx[inside] - cx) * 2.5, 0, W - 1)
            mapy[y0:y1, x0:x1][inside] = np.clip(cy - (yy[inside] - cy) * 2.5, 0, H - 1)
            use[y0:y1, x0:x1] |= inside
        drops = cv2.remap(blurred, mapx, mapy, cv2.INTER_LINEAR) * 1.08
        img[use] = drops[use]
        return img
