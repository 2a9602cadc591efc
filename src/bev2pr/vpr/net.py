"""``BEV2PRNet``: the two-stream place-recognition network of BEV²PR (paper §III-C to §III-E, Fig. 2).

::

    image ─ shared bottom (blocks 1–11, frozen, from Stage I) ─┬─ visual: copy of blocks 12–16 (trainable)
                                                               │          [+ conv_head] ─ aggregator ─ f_v (L2)
                                                               └─ structural: frozen Stage I (its blocks 12–16,
                                                                  depth/context, lift, splat, encoder down path)
                                                                  ─ FeatureRefinement ─ GeM ─ f_s (L2)
                                                                  (structural_layout: the predicted map ─
                                                                   MapLayout ─ f_s, see bev2pr.vpr.layout)
    f = concat(w_v · f_v, w_s · f_s)        (two learnable scalars; L2-normalised by default)

The frozen parts run under ``no_grad`` and stay in eval mode whatever ``train()`` says, so batch-norm
statistics never move. So do those of the visual stream's copy of Stage I's blocks 12–16 (``share_bottom``):
its weights train, its batch norms keep Stage I's statistics of the same images (the README's 3-epoch
tables were measured so). :meth:`BEV2PRNet.frozen` computes everything frozen (what a feature cache holds)
and :meth:`BEV2PRNet.from_frozen` the trainable rest.

Fusion and normalisation: the paper concatenates ``w_v·f_v`` and ``w_s·f_s`` and says nothing of a final
normalisation. Without one, growing both scalars inflates every distance and beats the triplet margin for
free; so ``f`` is L2-normalised by default (only the ratio ``w_v / w_s`` matters), and
``normalize_fused=False`` gives the literal reading.

Ablations (paper Table 4), by ``structural`` and ``share_bottom``:
① neither: a plain single-stream network on its own trunk (``visual_weights``);
② ``share_bottom`` only: the visual stream on Stage I's bottom, no structural stream;
③ ``structural`` only — read as *no sharing*: the structural stream keeps the whole frozen Stage I
  model, trunk included, and the visual stream runs its own trunk (one more bottom at inference);
④ both: BEV²PR.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bev2pr.aggregators import create_aggregator
from bev2pr.backbone import DEFAULT_TRUNK, HEAD_CHANNELS, TOP_CHANNELS, EfficientNetTrunk, check_trunk, normalize_images
from bev2pr.bev.model import CameraToBEV
from bev2pr.errors import Bev2prError
from bev2pr.vpr.cache import tensors_sha256
from bev2pr.vpr.layout import MapLayout, layout_options
from bev2pr.vpr.refinement import MOBILESAL_STAGES, FeatureRefinement

#: Stride of the refinement's first four stages for each Stage I tap (see :class:`FeatureRefinement`).
REFINEMENT_STRIDES = {"splat": (2, 2, 2, 2), "bottleneck": (1, 1, 2, 1), "decoder": (2, 2, 2, 2), "map": (2, 2, 2, 1)}


class Descriptors(NamedTuple):
    """The three descriptors of a batch: ``fused`` ``(B, D)`` (the place descriptor), ``visual``
    ``(B, D_v)`` and ``structural`` ``(B, D_s)`` (``None`` without the structural stream), rows L2-normalised
    (``fused`` unless ``normalize_fused=False``)."""

    fused: Tensor
    visual: Tensor
    structural: Tensor | None


def _freeze(module: nn.Module) -> nn.Module:
    for p in module.parameters():
        p.requires_grad_(False)
    return module.eval()


class BEV2PRNet(nn.Module):
    """The BEV²PR network (module doc).

    Args:
        stage1: the trained Stage I model (frozen here); needed for ``structural`` or ``share_bottom``.
        aggregator: registry name of the visual stream's aggregator (plugins included).
        aggregator_kwargs: its options (``bev2pr.aggregators.PAPER_640[name]`` for the paper's).
        descriptor_dim: length of the fused descriptor (paper: 640 for every method).
        structural_dim: length of ``f_s``; the visual stream gives ``descriptor_dim − structural_dim``
            (all of it without the structural stream).
        structural: run the structural stream.
        share_bottom: the visual stream sits on Stage I's frozen bottom; otherwise on its own trunk.
        visual_weights: weights of the trunk the visual stream owns (``none``, ``imagenet`` or a file): its
            whole trunk without sharing, else only ``conv_head`` when ``visual_head``.
        visual_head: keep ``conv_head`` (1280 channels) in the visual stream.
        train_visual_bottom: without sharing, also train the visual trunk's bottom (frozen by default).
        bev_tap: the Stage I features the structural stream refines: ``bottleneck``, ``splat``, ``decoder`` or
            ``map`` (:meth:`bev2pr.bev.CameraToBEV.bev_features`).
        normalize_fused: L2-normalise ``f`` (module doc).
        structural_aggregator: registry name of the structural stream's pooling after the refinement (paper:
            ``gem``); a layout-keeping one (``convap``) is the documented alternative for maps whose places
            differ by where things are rather than what is there.
        structural_aggregator_kwargs: its options (e.g. ``{s1: 4, s2: 4}`` for ``convap``).
        normalize_bev: divide each image's BEV features by their mean magnitude (over channels and cells)
            before the refinement, so that the structural stream sees where things lie rather than how sure
            Stage I is of them: at night and in rain its maps are fainter, not elsewhere.
        structural_head: channels of an expansion between the refinement and its pooling, a 1×1 convolution,
            batch norm and SiLU as EfficientNet's ``conv_head`` (0: none, the pooling reads the refinement's
            last block, a linear bottleneck whose negative half GeM clamps away).
        w_s_init: initial value of the fusion weight ``w_s`` (``w_v`` starts at 1).
        refinement_strides: strides of the refinement's first four stages (``None``: the tap's default,
            ``REFINEMENT_STRIDES``; MobileSal's own are ``(2, 2, 2, 2)``, which bring the 13 × 13 bottleneck to
            1 × 1, so that GeM pools nothing).
        structural_layout: replace the refinement and its pooling by :class:`~bev2pr.vpr.layout.MapLayout` with
            these options (e.g. ``{grid: 10, hidden: 32}``): Stage I's map on a coarse grid plus a learned,
            zero-initialised residual, a descriptor that keeps where things lie and starts from Stage I's maps.
            Needs ``bev_tap: map`` and ``structural_dim`` = classes × grid cells (``None``: the paper's stream).
        visual_trunk: the trunk (:data:`bev2pr.backbone.TRUNKS`) of the parts the visual stream owns (``None``:
            Stage I's, else ``efficientnet_b0``); on the shared bottom only Stage I's own trunk fits.
        fusion_gate: scale each image's visual descriptor by a learned gate ``g = 2·sigmoid(a·f_v + b)`` before the
            concatenation, ``f = concat(g·w_v·f_v, w_s·f_s)`` (a deviation from the paper; ``a``, ``b`` start at 0,
            so ``g`` starts at 1, the paper's fusion): an image whose appearance misleads (night against a day
            database) can lean on its structure, and one whose appearance is sure on it.
    """

    def __init__(self, stage1: CameraToBEV | None = None, aggregator: str = "convap",
                 aggregator_kwargs: dict | None = None, descriptor_dim: int = 640, structural_dim: int = 128,
                 structural: bool = True, share_bottom: bool = True, visual_weights: str = "none",
                 visual_head: bool = True, train_visual_bottom: bool = False, bev_tap: str = "bottleneck",
                 normalize_fused: bool = True, structural_aggregator: str = "gem",
                 structural_aggregator_kwargs: dict | None = None, normalize_bev: bool = False,
                 structural_head: int = 0, w_s_init: float = 1.0,
                 refinement_strides: Sequence[int] | None = None, structural_layout: dict | None = None,
                 visual_trunk: str | None = None, fusion_gate: bool = False) -> None:
        super().__init__()
        if (structural or share_bottom) and stage1 is None:
            raise Bev2prError("the structural stream and the shared bottom need a Stage I model (stage1); for a "
                              "plain single-stream network use structural=False, share_bottom=False")
        if bev_tap not in REFINEMENT_STRIDES:
            raise Bev2prError(f"bev_tap must be one of {', '.join(REFINEMENT_STRIDES)}, got {bev_tap!r}")
        if structural and not 0 < structural_dim < descriptor_dim:
            raise Bev2prError(f"structural_dim must lie in (0, descriptor_dim={descriptor_dim}), got {structural_dim}")
        self.structural, self.share_bottom, self.bev_tap = structural, share_bottom, bev_tap
        self.normalize_fused, self.normalize_bev = normalize_fused, normalize_bev
        self.stage1 = _freeze(stage1) if stage1 is not None else None
        stage1_trunk = stage1.trunk.name if stage1 is not None else DEFAULT_TRUNK
        trunk = stage1_trunk if visual_trunk is None else check_trunk(visual_trunk)
        if share_bottom and trunk != stage1_trunk:
            raise Bev2prError(f"visual_trunk {visual_trunk!r} cannot sit on Stage I's shared bottom, which is "
                              f"{stage1_trunk}: drop visual_trunk, or give share_bottom: false")
        own = None if share_bottom and not visual_head else EfficientNetTrunk(visual_weights, visual_head, trunk)
        if share_bottom:
            self.own_bottom = None
            self.visual_top = copy.deepcopy(stage1.trunk.top)  # trainable copy of blocks 12–16
            for p in self.visual_top.parameters():
                p.requires_grad_(True)
        else:
            self.own_bottom = own.bottom if train_visual_bottom else _freeze(own.bottom)
            self.visual_top = own.top
            self.register_buffer("mean", own.mean.clone(), persistent=False)
            self.register_buffer("std", own.std.clone(), persistent=False)
        self.visual_head = own.head if visual_head else None
        self.train_visual_bottom = train_visual_bottom
        visual_dim = descriptor_dim - structural_dim if structural else descriptor_dim
        self.aggregator = create_aggregator(aggregator, HEAD_CHANNELS if visual_head else TOP_CHANNELS,
                                            out_dim=visual_dim, **(aggregator_kwargs or {}))
        structural_layout = layout_options(structural_layout)
        self.layout = None
        if structural and structural_layout is not None:
            if bev_tap != "map":
                raise Bev2prError(f"structural_layout pools Stage I's predicted map: it needs bev_tap: map, "
                                  f"got {bev_tap!r}")
            self.layout = MapLayout(stage1.tap_channels("map"), **structural_layout)
            if structural_dim != self.layout.out_dim:
                g = self.layout.grid
                raise Bev2prError(f"structural_layout {structural_layout} gives a {self.layout.out_dim}-d structural "
                                  f"descriptor ({self.layout.channels} classes × {g[0]} × {g[1]} cells): set "
                                  f"structural_dim: {self.layout.out_dim} (got {structural_dim})")
        if structural and self.layout is None:
            tap_channels = stage1.tap_channels(bev_tap)
            strides = REFINEMENT_STRIDES[bev_tap] if refinement_strides is None else refinement_strides
            if (not isinstance(strides, Sequence) or isinstance(strides, str) or len(strides) != 4
                    or any(s not in (1, 2) for s in strides)):
                raise Bev2prError(f"refinement_strides are the strides of the refinement's first four stages, each "
                                  f"1 or 2, e.g. {list(REFINEMENT_STRIDES[bev_tap])}; got {refinement_strides!r}")
            stages = [(t, c, n, int(s)) for (t, c, n, _), s in zip(MOBILESAL_STAGES[:4], strides)]
            self.refinement = FeatureRefinement(tap_channels, structural_dim, last_stride=1, stages=stages)
            if isinstance(structural_head, bool) or not isinstance(structural_head, int) or structural_head < 0:
                raise Bev2prError(f"structural_head must be an integer ≥ 0 (channels; 0: none), "
                                  f"got {structural_head!r}")
            self.structural_head = nn.Sequential(
                nn.Conv2d(structural_dim, structural_head, 1, bias=False), nn.BatchNorm2d(structural_head),
                nn.SiLU(inplace=True)) if structural_head else None
            try:
                self.structural_pool = create_aggregator(structural_aggregator, structural_head or structural_dim,
                                                         out_dim=structural_dim, **(structural_aggregator_kwargs or {}))
            except Bev2prError as err:  # say which of the two aggregators is wrong
                raise err.within("structural_aggregator") from None
            except TypeError as err:
                raise TypeError(f"structural_aggregator: {err}") from None
        if fusion_gate and not structural:
            raise Bev2prError("fusion_gate weighs the visual descriptor against the structural one: it needs "
                              "structural: true")
        self.fusion_gate = nn.Linear(visual_dim, 1) if fusion_gate else None
        if self.fusion_gate is not None:
            nn.init.zeros_(self.fusion_gate.weight)
            nn.init.zeros_(self.fusion_gate.bias)
        if structural:
            self.w_v = nn.Parameter(torch.ones(()))
            self.w_s = nn.Parameter(torch.tensor(float(w_s_init)))
        self.descriptor_dim, self.visual_dim = descriptor_dim, visual_dim
        self.structural_dim = structural_dim if structural else 0

    # --- frozen / trainable parts ----------------------------------------------------------------------
    def train(self, mode: bool = True) -> BEV2PRNet:
        super().train(mode)
        if self.stage1 is not None:
            self.stage1.eval()  # frozen: batch-norm statistics never move
        if self.own_bottom is not None and not self.train_visual_bottom:
            self.own_bottom.eval()
        if self.share_bottom:
            self.visual_top.eval()  # Stage I's batch-norm statistics (module doc); its weights still train
        return self

    def new_parameters(self, random_head: bool = False) -> list[nn.Parameter]:
        """The parameters of the parts that start from random weights (``BEV2PRModule``'s ``new_lr``): the
        aggregator, the refinement, the map layout, the structural head and pooling, the fusion scalars and, with
        ``random_head`` (a visual head of no pretrained weights, ``visual_weights: none``), ``conv_head`` + ``bn2``."""
        parts = (self.aggregator, getattr(self, "refinement", None), self.layout, self.fusion_gate,
                 getattr(self, "structural_pool", None), getattr(self, "structural_head", None),
                 self.visual_head if random_head else None)
        scalars = [getattr(self, w) for w in ("w_v", "w_s") if hasattr(self, w)]
        return [p for m in parts if m is not None for p in m.parameters()] + scalars

    def _visual_bottom(self, image: Tensor) -> Tensor:
        if self.share_bottom:
            trunk = self.stage1.trunk
            return trunk.bottom(trunk.normalize(image))
        return self.own_bottom(normalize_images(image, self.mean, self.std, self.own_bottom[0].weight))

    def frozen(self, image: Tensor, intrinsics: Tensor | None = None, post_rot: Tensor | None = None,
               post_tran: Tensor | None = None, bev_from_camera: Tensor | None = None,
               bev: bool | None = None) -> dict[str, Tensor]:
        """What the frozen parts compute for ``(B, 3, H, W)`` uint8 images and their cameras:
        ``block11`` (the visual stream's input, ``(B, 112, H/16, W/16)``) and, with the structural stream,
        ``bev`` (its input, see ``bev_tap``). A feature cache stores exactly these.

        ``bev`` (default: ``structural``) computes ``bev`` whenever there is a Stage I model, so that one
        cache serves a network with and one without the structural stream on the same Stage I."""
        bev = self.structural if bev is None else bev and self.stage1 is not None
        out: dict[str, Tensor] = {}
        with torch.no_grad():
            if self.own_bottom is None or not self.train_visual_bottom:
                out["block11"] = self._visual_bottom(image)
            if bev:
                if any(c is None for c in (intrinsics, post_rot, post_tran, bev_from_camera)):
                    raise Bev2prError("the structural stream needs the cameras: intrinsics, post_rot, post_tran, "
                                      "bev_from_camera")
                trunk = self.stage1.trunk
                f11 = out["block11"] if self.share_bottom else trunk.bottom(trunk.normalize(image))
                out["bev"] = self.stage1.bev_features(f11, intrinsics, post_rot, post_tran, bev_from_camera,
                                                      tap=self.bev_tap)
        if "block11" not in out:  # the visual bottom trains: outside no_grad
            out["block11"] = self._visual_bottom(image)
        return out

    def frozen_key(self) -> dict:
        """What :meth:`frozen`'s output depends on in the network, for a feature cache's key: the frozen parts'
        weights (sha256), the tap, the sharing and ``bev``. With a Stage I model a cache always holds its BEV
        features too: one cache for the with / without BEV pair of the same Stage I (Table 3's rows)."""
        frozen = nn.ModuleList([m for m in (self.stage1, self.own_bottom) if m is not None])
        return {"frozen": tensors_sha256(frozen), "tap": self.bev_tap, "share": self.share_bottom,
                "bev": self.stage1 is not None}

    def visual_map(self, block11: Tensor) -> Tensor:
        """The visual stream's feature map before its aggregator: ``block11`` ``(B, 112, H/16, W/16)`` →
        ``(B, 1280, H/32, W/32)`` (``HEAD_CHANNELS``; without ``visual_head`` ``TOP_CHANNELS``, 320)."""
        fmap = self.visual_top(block11)
        return self.visual_head(fmap) if self.visual_head is not None else fmap

    def from_frozen(self, frozen: dict[str, Tensor]) -> Descriptors:
        """The trainable parts: descriptors from :meth:`frozen`'s output."""
        fmap = self.visual_map(frozen["block11"])
        f_v = self.aggregator(fmap)
        if not self.structural:
            return Descriptors(f_v, f_v, None)
        bev = frozen["bev"].to(fmap.dtype)
        if self.normalize_bev:
            bev = bev / bev.abs().mean(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6)
        if self.layout is not None:
            f_s = self.layout(bev)
        else:
            refined = self.refinement(bev)
            if self.structural_head is not None:
                refined = self.structural_head(refined)
            f_s = self.structural_pool(refined)
        visual = self.w_v * f_v
        if self.fusion_gate is not None:
            visual = visual * 2.0 * torch.sigmoid(self.fusion_gate(f_v))
        fused = torch.cat([visual, self.w_s * f_s], dim=1)
        if self.normalize_fused:
            fused = F.normalize(fused, dim=1)
        return Descriptors(fused, f_v, f_s)

    def forward(self, image: Tensor, intrinsics: Tensor | None = None, post_rot: Tensor | None = None,
                post_tran: Tensor | None = None, bev_from_camera: Tensor | None = None) -> Descriptors:
        """``(B, 3, H, W)`` uint8 images (and, for the structural stream, their cameras as in
        :class:`bev2pr.bev.CameraToBEV`) → :class:`Descriptors`."""
        return self.from_frozen(self.frozen(image, intrinsics, post_rot, post_tran, bev_from_camera))

    def embed(self, *args, **kwargs) -> Tensor:
        """The place descriptor ``f`` ``(B, descriptor_dim)``."""
        return self(*args, **kwargs).fused
