"""``FeatureRefinement``: the structural stream's refinement of BEV features (paper §III-C).

After the depth stream of MobileSal (Wu et al., TPAMI 2021): five stages of two inverted-residual
blocks each (expansion 1, 4, 4, 4, 4; widths 16, 32, 64, 96, 320; each stage opening with a stride-2
block, as the RGB backbone's stages do). MobileSal feeds it a one-channel depth image; here it reads the
BEV features of the frozen Stage I model, and the last stage is modified for them, as the paper says:
it keeps the resolution (stride 1: a 100 × 100 BEV map is already small after four halvings, 7 × 7
cells of about 7 m) and outputs ``out_channels``, the width of the structural descriptor after GeM.
"""
from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from bev2pr.errors import Bev2prError

#: (expansion, channels, blocks, stride) of the five stages; the last stage's channels and stride are the
#: BEV modification (MobileSal: 320 channels, stride 2).
MOBILESAL_STAGES = ((1, 16, 2, 2), (4, 32, 2, 2), (4, 64, 2, 2), (4, 96, 2, 2), (4, 320, 2, 2))


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1×1 expand (ReLU6), 3×3 depthwise (ReLU6), 1×1 project; residual when shapes allow."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = cin * expansion
        layers: list[nn.Module] = []
        if expansion != 1:
            layers += [nn.Conv2d(cin, hidden, 1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU6(inplace=True)]
        layers += [nn.Conv2d(hidden, hidden, 3, stride, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden),
                   nn.ReLU6(inplace=True), nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout)]
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: Tensor) -> Tensor:
        return x + self.block(x) if self.residual else self.block(x)


class FeatureRefinement(nn.Module):
    """Five inverted-residual stages over BEV features: ``(B, in_channels, H, W) → (B, out_channels, h, w)``.

    Args:
        in_channels: channels of the BEV features (the Stage I tap).
        out_channels: channels of the last stage, i.e. the structural descriptor's length after GeM.
        last_stride: stride of the last stage (1: the BEV modification; 2: MobileSal's depth stream).
        stages: ``(expansion, channels, blocks, stride)`` of the first four stages.
    """

    def __init__(self, in_channels: int, out_channels: int = 128, last_stride: int = 1,
                 stages: Sequence[tuple[int, int, int, int]] = MOBILESAL_STAGES[:4]) -> None:
        super().__init__()
        if len(stages) != 4:
            raise Bev2prError(f"FeatureRefinement has five stages: give the first four, got {len(stages)}")
        t_last, _, n_last, _ = MOBILESAL_STAGES[4]
        blocks: list[nn.Module] = []
        cin = in_channels
        for t, c, n, s in [*stages, (t_last, out_channels, n_last, last_stride)]:
            for k in range(n):
                blocks.append(InvertedResidual(cin, c, s if k == 0 else 1, t))
                cin = c
        self.blocks = nn.Sequential(*blocks)
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> Tensor:
        return self.blocks(x)
