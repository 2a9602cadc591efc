"""``CameraToBEV``: the Stage I model (paper §III-B), Lift-Splat style, from one front image.

::

    image ─ EfficientNet-B0 ─ block 11 (stride 16) ─┬─ concat ─ DepthContextHead ─ depth (D bins) ⊗ context (C)
                            └ block 16 (stride 32) ─ up×2 ┘                 │
                  frustum (intrinsics, post_rot/post_tran, bev_from_camera) ─ lift ─ VoxelPooling (splat)
                                                                             │
                                     BEVEncoder (U-Net over the coarse grid) ─ BEVHead ─ (n_classes, H, W) logits

The splat runs on a grid ``splat_factor`` times coarser than the ground truth (0.5 m by default):
one front camera fills only a few thousand of the 40,000 fine cells, and the coarse grid both fills
better and makes the encoder — the most expensive part of the model at full resolution — four times
cheaper; a sub-pixel head restores the 0.25 m output.

The ground prior (``ground_prior=True``): every BEV class lies on the road, so the depth logits get a
learnable multiple of ``−½ (z / 0.5 m)²`` of each frustum point's height ``z`` above the ground plane of
the BEV frame, for the rays that meet the ground within the depth range. The depth distribution then
starts where a flat road would put it, and the network learns the rest; it changes no layer.

Stage II taps :meth:`CameraToBEV.bev_features`: the encoder's bottleneck at 1/8 of the coarse grid's
resolution, see its docstring.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev2pr.backbone import BOTTOM_CHANNELS, BOTTOM_STRIDE, DEFAULT_TRUNK, TOP_CHANNELS, EfficientNetTrunk
from bev2pr.bev.lift import DepthBins, SplatPlan, VoxelPooling, frustum, lift
from bev2pr.errors import Bev2prError
from bev2pr.geometry import CLASSES, BEVGrid, check_classes
from bev2pr.utils.config import as_config, init_args

GROUND_SIGMA_M = 0.5


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    """``k``×``k`` convolution (same padding, no bias), batch norm, ReLU: ``(B, cin, H, W) → (B, cout, H/s, W/s)``."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class DepthContextHead(nn.Module):
    """``concat(up×2(block 16), block 11)`` → a depth distribution over ``depth_bins`` and ``context`` channels.

    Output: ``(B, D + C, H/16, W/16)`` logits of the depth bins followed by the context features.
    """

    def __init__(self, depth_bins: int, context: int, mid: int = 128) -> None:
        super().__init__()
        self.depth_bins, self.context = depth_bins, context
        self.reduce = conv_bn_relu(BOTTOM_CHANNELS + TOP_CHANNELS, mid, k=1)
        self.mix = conv_bn_relu(mid, mid)
        self.out = nn.Conv2d(mid, depth_bins + context, 1)

    def forward(self, block11: Tensor, block16: Tensor) -> Tensor:
        up = F.interpolate(block16, size=block11.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.mix(self.reduce(torch.cat([up, block11], dim=1))))


class BEVEncoder(nn.Module):
    """A small U-Net over the splatted grid: three stride-2 stages down, three up with additive skips.

    Input ``(B, C_in, h, w)``; output ``(B, channels[0], h, w)``. The deepest stage, ``(B, channels[2],
    h/8, w/8)`` (:meth:`encode`'s last), is what Stage II's structural stream reads. Skips are added
    (after a 1×1 projection of the coarser map), not concatenated: at 100 × 100 cells a concatenation
    would double the cost of the widest convolutions.

    Args:
        in_channels: channels of the splatted features.
        channels: widths at 1, 1/2 and 1/4 of the input resolution; the bottleneck (1/8) keeps the last.
    """

    def __init__(self, in_channels: int, channels: Sequence[int] = (32, 64, 128)) -> None:
        super().__init__()
        c0, c1, c2 = channels
        self.stem = nn.Sequential(conv_bn_relu(in_channels, c0, k=1), conv_bn_relu(c0, c0))
        self.down1 = nn.Sequential(conv_bn_relu(c0, c1, stride=2), conv_bn_relu(c1, c1))
        self.down2 = nn.Sequential(conv_bn_relu(c1, c2, stride=2), conv_bn_relu(c2, c2))
        self.down3 = nn.Sequential(conv_bn_relu(c2, c2, stride=2), conv_bn_relu(c2, c2))
        self.lat2, self.up2 = conv_bn_relu(c2, c2, k=1), conv_bn_relu(c2, c2)
        self.lat1, self.up1 = conv_bn_relu(c2, c1, k=1), conv_bn_relu(c1, c1)
        self.lat0, self.up0 = conv_bn_relu(c1, c0, k=1), conv_bn_relu(c0, c0)
        self.out_channels, self.bottleneck_channels = c0, c2

    @staticmethod
    def _up(x: Tensor, lateral: nn.Module, skip: Tensor) -> Tensor:
        return F.interpolate(lateral(x), size=skip.shape[-2:], mode="bilinear", align_corners=False) + skip

    def encode(self, x: Tensor) -> list[Tensor]:
        """The down path: ``[s0, s1, s2, s3]`` at 1, 1/2, 1/4 and 1/8 of the input resolution."""
        s0 = self.stem(x)
        s1 = self.down1(s0)
        s2 = self.down2(s1)
        return [s0, s1, s2, self.down3(s2)]

    def forward(self, x: Tensor) -> Tensor:
        s0, s1, s2, s3 = self.encode(x)
        u2 = self.up2(self._up(s3, self.lat2, s2))
        u1 = self.up1(self._up(u2, self.lat1, s1))
        return self.up0(self._up(u1, self.lat0, s0))


class BEVHead(nn.Module):
    """Per-class logits at ``factor`` times the encoder's resolution (sub-pixel convolution).

    ``prior``: the probability every cell starts at (the bias is ``log(prior / (1 − prior))``, as in
    RetinaNet, Lin et al. 2017); ``None``: PyTorch's default initialisation, which starts at 0.5.
    """

    def __init__(self, in_channels: int, n_classes: int, factor: int, prior: float | None = None) -> None:
        super().__init__()
        self.factor = factor
        self.conv = nn.Conv2d(in_channels, n_classes * factor * factor, 1)
        if prior is not None:
            if not 0.0 < prior < 1.0:
                raise Bev2prError(f"head_prior must be a probability in (0, 1) or None, got {prior!r}")
            nn.init.constant_(self.conv.bias, math.log(prior / (1.0 - prior)))

    def forward(self, x: Tensor) -> Tensor:
        return F.pixel_shuffle(self.conv(x), self.factor) if self.factor > 1 else self.conv(x)


#: The ``"map"`` tap averages the predicted map over this many cells a side (:meth:`CameraToBEV.bev_features`).
MAP_TAP_POOL = 4


class CameraToBEV(nn.Module):
    """Stage I: one front image and its camera → BEV logits of the map classes (module doc).

    Args:
        grid: the output grid (the ground truth's; :meth:`bev2pr.data.RasterConfig.grid`).
        classes: the classes predicted, a subset of :data:`bev2pr.geometry.CLASSES` (channel order kept).
        weights: trunk weights, ``"none"``, ``"imagenet"`` or a file (:mod:`bev2pr.backbone`).
        depth: the depth bins of the frustum.
        context_channels: feature channels lifted per frustum point.
        splat_factor: the splat grid is this many times coarser than ``grid``.
        encoder_channels: widths of the BEV encoder (:class:`BEVEncoder`).
        z_range: heights kept by the splat, m.
        ground_prior: add the ground prior to the depth logits (module doc).
        frustum_upsample: lift a frustum this many times denser than the stride-16 features (the depth
            and context maps bilinearly upsampled): one front camera at a small input leaves most BEV
            cells without a point, and a denser frustum fills them at little cost.
        head_prior: the probability each map cell starts at (:class:`BEVHead`): the classes are thin
            lines, and a head that starts at 0.5 predicts nothing for its first epochs.
        trunk: the image trunk, ``efficientnet_b0`` (the paper's) or ``efficientnet_lite0``
            (:data:`bev2pr.backbone.TRUNKS`); Stage II reads it from Stage I's checkpoint.

    ``forward(image, intrinsics, post_rot, post_tran, bev_from_camera)``: ``image`` ``(B, 3, H, W)`` in
    ``[0, 255]`` (uint8), ``intrinsics`` ``(B, 3, 3)`` of the original image, ``post_rot`` ``(B, 3, 3)``
    and ``post_tran`` ``(B, 3)`` its resize + crop, ``bev_from_camera`` ``(B, 4, 4)``; returns logits
    ``(B, len(classes), *grid.shape)`` in the BEV frame (row 0 far, column 0 left).
    """

    def __init__(self, grid: BEVGrid = BEVGrid(), classes: Sequence[str] = CLASSES, weights: str = "none",
                 depth: DepthBins = DepthBins(), context_channels: int = 64, splat_factor: int = 2,
                 encoder_channels: Sequence[int] = (32, 64, 128), z_range: tuple[float, float] = (-10.0, 10.0),
                 ground_prior: bool = True, frustum_upsample: int = 2, head_prior: float | None = 0.02,
                 trunk: str = DEFAULT_TRUNK) -> None:
        super().__init__()
        if frustum_upsample not in (1, 2, 4, 8, 16):
            raise Bev2prError(f"frustum_upsample must be one of 1, 2, 4, 8, 16 (a divisor of the feature stride "
                              f"16), got {frustum_upsample!r}")
        self.frustum_upsample = frustum_upsample
        self.grid, self.classes = grid, check_classes(classes)
        H, W = grid.shape
        if splat_factor < 1 or H % splat_factor or W % splat_factor:
            raise Bev2prError(f"splat_factor must be a positive divisor of the grid shape {grid.shape}, "
                              f"got {splat_factor}")
        self.depth = depth
        self.register_buffer("depths", depth.values(), persistent=False)
        self.trunk = EfficientNetTrunk(weights, with_head=False, trunk=trunk)
        self.image_head = DepthContextHead(len(self.depths), context_channels)
        self.splat_grid = grid.coarsen(splat_factor)
        self.splat = VoxelPooling(self.splat_grid, z_range)
        self.encoder = BEVEncoder(context_channels, encoder_channels)
        self.head = BEVHead(self.encoder.out_channels, len(self.classes), splat_factor, head_prior)
        self.ground_prior = ground_prior
        self.prior_scale = nn.Parameter(torch.ones(())) if ground_prior else None

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any], weights: str | None = None) -> CameraToBEV:
        """An untrained model shaped by Stage I's hyper-parameters: a checkpoint's ``hyper_parameters``, i.e.
        :class:`~bev2pr.bev.BEVPretrainModule`'s arguments (those this class does not take are ignored; with
        ``channels_last`` the model is made channels-last, as the module makes it). ``weights`` replaces the
        recorded trunk weights, e.g. ``"none"`` where a state dict brings every weight."""
        kwargs = {k: hparams[k] for k in init_args(cls) if k in hparams}
        if "grid" in kwargs:
            kwargs["grid"] = as_config(BEVGrid, kwargs["grid"], "grid")
        if "depth" in kwargs:
            kwargs["depth"] = as_config(DepthBins, kwargs["depth"], "depth")
        for k in ("encoder_channels", "z_range"):
            if k in kwargs:
                kwargs[k] = tuple(kwargs[k])
        if weights is not None:
            kwargs["weights"] = weights
        model = cls(**kwargs)
        return model.to(memory_format=torch.channels_last) if hparams.get("channels_last") else model

    # --- the parts, for Stage II and for benchmarks ---------------------------------------------------
    def lift_points(self, feat_hw: tuple[int, int], intrinsics: Tensor, post_rot: Tensor, post_tran: Tensor,
                    bev_from_camera: Tensor) -> Tensor:
        """``(B, D, h, w, 3)`` BEV-frame positions of the frustum of a feature map of size ``feat_hw`` at
        stride ``16 / frustum_upsample``."""
        uvd = frustum(*feat_hw, BOTTOM_STRIDE // self.frustum_upsample, self.depths.float())
        return lift(uvd, intrinsics, post_rot, post_tran, bev_from_camera)

    def depth_prior(self, points: Tensor) -> Tensor:
        """``(B, D, h, w)`` ground-prior logits of the frustum points (zero for rays that miss the ground)."""
        z = points[..., 2]
        meets = (z.amin(dim=1, keepdim=True) < 0) & (z.amax(dim=1, keepdim=True) > 0)
        return torch.where(meets, -0.5 * (z / GROUND_SIGMA_M) ** 2, torch.zeros_like(z)).clamp(min=-30.0)

    #: Cameras whose frustum geometry :meth:`frustum_geometry` keeps (least recently used dropped first).
    GEOMETRY_CACHE_SIZE = 16

    def frustum_geometry(self, feat_hw: tuple[int, int], intrinsics: Tensor, post_rot: Tensor, post_tran: Tensor,
                         bev_from_camera: Tensor) -> tuple[Tensor, list[SplatPlan]]:
        """What the splat needs of each camera's frustum, which depends on nothing but the camera: the ground
        prior ``(B, D, h, w)`` (:meth:`depth_prior`) and one :class:`~bev2pr.bev.lift.SplatPlan` per sample.

        Computed once per distinct camera of the batch (a batch of one rig repeats one camera) and kept for the
        :data:`GEOMETRY_CACHE_SIZE` cameras last seen, keyed by the float32 values the lift reads, the feature
        size and the device; the same numbers as :meth:`lift_points`, :meth:`depth_prior` and
        :meth:`VoxelPooling.cells <bev2pr.bev.lift.VoxelPooling.cells>` computed every call."""
        B = intrinsics.shape[0]
        cams = (intrinsics, post_rot, post_tran, bev_from_camera)
        rows = torch.cat([c.detach().reshape(B, -1).to(torch.float32) for c in cams], dim=1).cpu().numpy()
        tag = (tuple(feat_hw), str(intrinsics.device))
        keys = [(tag, row.tobytes()) for row in rows]
        cache = self.__dict__.setdefault("_geometry_cache", OrderedDict())
        todo = list(dict.fromkeys(k for k in keys if k not in cache))
        if todo:
            first = [keys.index(k) for k in todo]
            sel = torch.tensor(first, device=intrinsics.device)
            points = self.lift_points(feat_hw, *(c.index_select(0, sel) for c in cams))
            prior = self.depth_prior(points)
            plans = self.splat.plan(points.reshape(len(todo), -1, 3), feat_hw)
            for i, k in enumerate(todo):
                cache[k] = (prior[i].clone(), plans[i])  # each its own storage, dropped on its own
        for k in keys:
            cache.move_to_end(k)
        while len(cache) > max(self.GEOMETRY_CACHE_SIZE, len(set(keys))):
            cache.popitem(last=False)
        return torch.stack([cache[k][0] for k in keys]), [cache[k][1] for k in keys]

    def _apply(self, fn, *args, **kwargs):
        self.__dict__.pop("_geometry_cache", None)  # .to(), .cuda(), .double(): start the geometry afresh
        return super()._apply(fn, *args, **kwargs)

    def _geometry_cacheable(self) -> bool:
        """Whether :meth:`splat_features` may use :meth:`frustum_geometry` and the sparse splat: not while
        tracing or exporting (a cache lookup would be baked into the graph), nor with ``fast_splat = False``."""
        if not self.fast_splat or torch.jit.is_tracing() or torch.jit.is_scripting():
            return False
        for name in ("is_compiling", "is_exporting"):  # torch.compile, torch.export (torch ≥ 2.3)
            check = getattr(getattr(torch, "compiler", None), name, None)
            if check is not None and check():
                return False
        return not torch.onnx.is_in_onnx_export()

    #: Set to ``False`` for the straightforward splat (lift, prior and cells every call, the full ``(B, D, h, w, C)``
    #: product, :meth:`VoxelPooling.forward <bev2pr.bev.lift.VoxelPooling.forward>`): the reference of the tests,
    #: and what tracing and export always use.
    fast_splat = True

    def splat_features(self, block11: Tensor, block16: Tensor, intrinsics: Tensor, post_rot: Tensor,
                       post_tran: Tensor, bev_from_camera: Tensor) -> Tensor:
        """Trunk features → the splatted BEV map ``(B, C, h_s, w_s)`` on the coarse grid."""
        B = block11.shape[0]
        D = len(self.depths)
        out = self.image_head(block11, block16).float()  # the splat sums in float32 under any autocast
        if self.frustum_upsample > 1:
            out = F.interpolate(out, scale_factor=self.frustum_upsample, mode="bilinear", align_corners=False)
        logits, context = out[:, :D], out[:, D:]
        if self._geometry_cacheable():
            prior, plans = self.frustum_geometry(out.shape[-2:], intrinsics, post_rot, post_tran, bev_from_camera)
            if self.ground_prior:
                logits = logits + self.prior_scale * prior
            return self.splat.pool_outer(plans, logits.softmax(dim=1), context)
        points = self.lift_points(out.shape[-2:], intrinsics, post_rot, post_tran, bev_from_camera)
        if self.ground_prior:
            logits = logits + self.prior_scale * self.depth_prior(points)
        prob = logits.softmax(dim=1)  # (B, D, h, w)
        feats = prob.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)  # (B, D, h, w, C)
        return self.splat(points.reshape(B, -1, 3), feats.reshape(B, -1, feats.shape[-1]))

    BEV_TAPS = ("splat", "bottleneck", "decoder", "map")

    def _check_tap(self, tap: str) -> None:
        if tap not in self.BEV_TAPS:
            raise Bev2prError(f"tap must be one of {', '.join(self.BEV_TAPS)}, got {tap!r}")

    def tap_channels(self, tap: str) -> int:
        """Channels of :meth:`bev_features` at ``tap``."""
        self._check_tap(tap)
        return {"splat": self.image_head.context, "bottleneck": self.encoder.bottleneck_channels,
                "decoder": self.encoder.out_channels, "map": len(self.classes)}[tap]

    def bev_features(self, block11: Tensor, intrinsics: Tensor, post_rot: Tensor, post_tran: Tensor,
                     bev_from_camera: Tensor, tap: str = "bottleneck") -> Tensor:
        """The BEV features Stage II's structural stream consumes, from the shared block-11 features.

        Runs the rest of the frozen Stage I model — its own blocks 12–16, the depth and context head,
        lift and splat — and then as much of the BEV encoder and head as ``tap`` asks for:

        - ``"splat"``: the splatted features ``(B, context_channels, h_s, w_s)`` (cheapest, but raw);
        - ``"bottleneck"`` (default): the encoder's three stride-2 stages, ``(B, encoder_channels[2], h_s/8,
          w_s/8)``, 13 × 13 cells of 4 m on the default 50 m grid: the most semantic BEV map and small;
        - ``"decoder"``: the whole encoder, up path included, ``(B, encoder_channels[0], h_s, w_s)``: the
          features the head reads;
        - ``"map"``: the predicted map itself, per-class probabilities area-averaged over 4 × 4 cells,
          ``(B, len(classes), H/4, W/4)`` (1 m cells on the default grid): what Stage I was trained to
          predict, so the tap least moved by light and weather; the averaging keeps a 0.25 m line as a
          quarter-strength 1 m one rather than skipping it, and makes refining it as cheap as the bottleneck.

        ``benchmarks/bev.py`` measures the bottleneck and splat taps against one trunk.
        """
        self._check_tap(tap)
        block16 = self.trunk.top(block11)
        bev = self.splat_features(block11, block16, intrinsics, post_rot, post_tran, bev_from_camera)
        if tap == "splat":
            return bev
        if tap == "bottleneck":
            return self.encoder.encode(bev)[-1]
        decoded = self.encoder(bev)
        if tap == "decoder":
            return decoded
        prob = self.head(decoded).sigmoid()
        return F.adaptive_avg_pool2d(prob, (prob.shape[-2] // MAP_TAP_POOL, prob.shape[-1] // MAP_TAP_POOL))

    def forward(self, image: Tensor, intrinsics: Tensor, post_rot: Tensor, post_tran: Tensor,
                bev_from_camera: Tensor) -> Tensor:
        feats = self.trunk(image)
        bev = self.splat_features(feats["block11"], feats["block16"], intrinsics, post_rot, post_tran,
                                  bev_from_camera)
        return self.head(self.encoder(bev))
