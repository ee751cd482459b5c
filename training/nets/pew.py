"""The PEW network (paper Fig. 4): RGB through a ResNet18, the occupancy view through a five-block
U-Net encoder, RGB features through three blocks, a merge module per shared level, and a U-Net
decoder whose map is sampled at the 9 subgoals.

Inputs are what the robot has, untouched: ``rgb`` (B, H, W, 3) uint8 and ``occupancy``
(B, N, N) uint8 with 1 = free. Normalisation happens inside, so the exported graph carries it.
``forward`` returns the raw head (B, 9, 7): ``S, d1, d2, cos 2th1, sin 2th1, cos 2th2, sin 2th2``;
regressing the doubled angle's cosine and sine removes the wrap-around at 0/pi.
``decode`` turns it into ``[S, d1, d2, th1, th2]``.

Only ONNX-friendly operations: fixed-size convolutions and pools, bilinear upsampling by a
factor, and a constant bilinear sampling matrix for the subgoals (no adaptive pools, no
grid_sample).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pew_runtime.contract.observation import grid_subgoals
from pew_runtime.contract.spec import Spec

RAW_DIM = 7
# ImageNet statistics: a sensible fixed normalisation even without ImageNet weights.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class PewNetConfig:
    variant: str = "full"  # "full": ResNet18 as in the paper; "lite": for an embedded CPU
    resnet_width: int = 64  # channels of ResNet18's first stage (64 in the standard net)
    resnet_blocks: tuple[int, ...] = (2, 2, 2, 2)  # (2, 2, 2, 2) is ResNet18
    rgb_downsample: int = 1  # average-pool the image by this factor before the ResNet
    occ_width: int = 16  # channels of the occupancy encoder's first block
    rgb_width: int = 64  # channels of the RGB feature blocks
    # Average-pool the occupancy view by this factor before the encoder. At 128 cells the
    # encoder's full-resolution blocks are most of lite's multiply-adds; pooling by 2 quarters
    # them.
    occ_downsample: int = 1

    @classmethod
    def preset(cls, variant: str) -> PewNetConfig:
        if variant == "full":
            return cls()
        if variant == "lite":
            return cls(
                "lite",
                resnet_width=16,
                resnet_blocks=(1, 1, 1, 1),
                rgb_downsample=2,
                occ_width=8,
                rgb_width=24,
            )
        if variant == "micro":  # lite on a 64 x 64 occupancy view: 3.3x fewer multiply-adds
            return replace(cls.preset("lite"), variant="micro", occ_downsample=2)
        if variant == "tiny":  # for tests only
            return cls(
                "tiny",
                resnet_width=8,
                resnet_blocks=(1, 1, 1, 1),
                rgb_downsample=4,
                occ_width=4,
                rgb_width=8,
            )
        raise ValueError(f"unknown PEW variant {variant!r} (choose full, lite, micro)")

    def to_dict(self) -> dict:
        return asdict(self)


def conv_bn_relu(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convolutions with an identity (or 1x1) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x), inplace=True)


class ResNet(nn.Module):
    """ResNet trunk (ResNet18 with the default blocks), no pooling head: output is stride 32."""

    def __init__(self, width: int, blocks: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages, c_in = [], width
        for k, n in enumerate(blocks):
            c_out = width * 2**k
            layers = [BasicBlock(c_in, c_out, 1 if k == 0 else 2)]
            layers += [BasicBlock(c_out, c_out, 1) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            c_in = c_out
        self.stages = nn.Sequential(*stages)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


def subgoal_sampling_matrix(spec: Spec, map_cells: int) -> torch.Tensor:
    """(map_cells^2, n_grid) bilinear weights that read the decoder map at each grid subgoal."""
    occ = spec.occupancy
    cell_m = occ.extent_m / map_cells
    weights = np.zeros((map_cells * map_cells, spec.subgoals.n_grid), dtype=np.float32)
    for k, (x, y) in enumerate(grid_subgoals(spec)):
        # Continuous map index of the subgoal (cell centres at integer + 0.5 from the corner).
        fi = (x + occ.extent_m / 2) / cell_m - 0.5
        fj = (y + occ.extent_m / 2) / cell_m - 0.5
        i0, j0 = math.floor(fi), math.floor(fj)
        for di, dj in ((0, 0), (0, 1), (1, 0), (1, 1)):
            w = (1 - abs(fi - (i0 + di))) * (1 - abs(fj - (j0 + dj)))
            i, j = min(max(i0 + di, 0), map_cells - 1), min(max(j0 + dj, 0), map_cells - 1)
            weights[i * map_cells + j, k] += w
    return torch.from_numpy(weights)


class PewNet(nn.Module):
    def __init__(self, spec: Spec, cfg: PewNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or PewNetConfig()
        cfg = self.cfg
        if cfg.occ_downsample < 1 or spec.occupancy.cells % cfg.occ_downsample:
            raise ValueError(
                f"occ_downsample must be a positive divisor of occupancy.cells "
                f"({spec.occupancy.cells}), got {cfg.occ_downsample}"
            )
        n = spec.occupancy.cells // cfg.occ_downsample  # the view the encoder sees
        if n % 32:
            raise ValueError(f"occupancy.cells / occ_downsample must be a multiple of 32, got {n}")
        self.rgb_size = (spec.camera.height, spec.camera.width)
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1) * 255.0)
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1) * 255.0)

        c = cfg.occ_width
        occ_ch = [c, 2 * c, 4 * c, 8 * c, 8 * c]  # five encoder blocks, each halves the map
        self.occ_blocks = nn.ModuleList()
        c_in = 1
        for c_out in occ_ch:
            self.occ_blocks.append(
                nn.Sequential(conv_bn_relu(c_in, c_out), conv_bn_relu(c_out, c_out))
            )
            c_in = c_out

        self.resnet = ResNet(cfg.resnet_width, cfg.resnet_blocks)
        # RGB features, resized to the map of the occupancy encoder's third level, then three
        # blocks that follow its last three levels so each can be merged with its peer.
        self.rgb_level_cells = n // 8
        r = cfg.rgb_width
        self.rgb_in = nn.Sequential(
            nn.Conv2d(self.resnet.out_channels, r, 1), nn.ReLU(inplace=True)
        )
        self.rgb_blocks = nn.ModuleList(
            [conv_bn_relu(r, r), conv_bn_relu(r, r, stride=2), conv_bn_relu(r, r, stride=2)]
        )
        self.merge = nn.ModuleList([conv_bn_relu(occ_ch[k] + r, occ_ch[k]) for k in (2, 3, 4)])

        # Decoder: 1/32 -> 1/16 -> 1/8 -> 1/4 of the view, with skips from the encoder.
        self.dec = nn.ModuleList(
            [
                conv_bn_relu(occ_ch[4] + occ_ch[3], occ_ch[3]),
                conv_bn_relu(occ_ch[3] + occ_ch[2], occ_ch[2]),
                conv_bn_relu(occ_ch[2] + occ_ch[1], occ_ch[1]),
            ]
        )
        self.head = nn.Conv2d(occ_ch[1], RAW_DIM, 1)
        self.map_cells = n // 4
        self.register_buffer("sample", subgoal_sampling_matrix(spec, self.map_cells))

    def normalise_rgb(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> normalised (B, 3, H', W') float, downsampled for lite nets."""
        img = rgb.permute(0, 3, 1, 2).to(torch.float32)
        img = (img - self.rgb_mean) / self.rgb_std
        if self.cfg.rgb_downsample > 1:
            img = F.avg_pool2d(img, self.cfg.rgb_downsample)
        return img

    def rgb_features(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, C) global-average-pooled ResNet features: the hl-lidar-rgb ablation's input."""
        return self.resnet(self.normalise_rgb(rgb)).mean(dim=(2, 3))

    def forward(self, rgb: torch.Tensor, occupancy: torch.Tensor) -> torch.Tensor:
        # Occupancy encoder; keep each level's features for the merges and skips.
        x = occupancy.to(torch.float32).unsqueeze(1)
        if self.cfg.occ_downsample > 1:  # free fraction of each coarse cell
            x = F.avg_pool2d(x, self.cfg.occ_downsample)
        x = x * 2.0 - 1.0
        levels = []
        for block in self.occ_blocks:
            x = F.max_pool2d(block(x), 2)
            levels.append(x)

        feat = self.rgb_in(self.resnet(self.normalise_rgb(rgb)))
        scale = self.rgb_level_cells // feat.shape[-1]
        if scale > 1:
            feat = F.interpolate(feat, scale_factor=scale, mode="bilinear", align_corners=False)
        for k, block in enumerate(self.rgb_blocks):
            feat = block(feat)
            levels[2 + k] = self.merge[k](torch.cat([levels[2 + k], feat], dim=1))

        y = levels[4]
        for k, block in enumerate(self.dec):
            y = F.interpolate(y, scale_factor=2, mode="nearest")
            y = block(torch.cat([y, levels[3 - k]], dim=1))
        raw = self.head(y).flatten(2)  # (B, 7, map_cells^2)
        return torch.matmul(raw, self.sample).transpose(1, 2)  # (B, n_grid, 7)


def decode(raw: torch.Tensor) -> torch.Tensor:
    """Raw head (..., 7) -> ``[S, d1, d2, th1, th2]`` with angles in [0, pi)."""
    sdd = raw[..., 0:3].clamp(0.0, 1.0)
    th1 = 0.5 * torch.atan2(raw[..., 4], raw[..., 3])
    th2 = 0.5 * torch.atan2(raw[..., 6], raw[..., 5])
    # Python-style modulo written out: exporters differ on remainder/fmod semantics.
    th = torch.stack([th1, th2], dim=-1)
    th = th - torch.floor(th / math.pi) * math.pi
    # Rounding can land exactly on pi for an angle just below 0; keep the documented [0, pi).
    th = torch.where(th >= math.pi, th - math.pi, th)
    return torch.cat([sdd, th], dim=-1)


def encode_targets(labels: torch.Tensor) -> torch.Tensor:
    """Labels (..., 5) -> raw-head targets (..., 7)."""
    th1, th2 = labels[..., 3], labels[..., 4]
    return torch.stack(
        [
            labels[..., 0],
            labels[..., 1],
            labels[..., 2],
            torch.cos(2 * th1),
            torch.sin(2 * th1),
            torch.cos(2 * th2),
            torch.sin(2 * th2),
        ],
        dim=-1,
    )


def pew_loss(raw: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """MSE on S, d1, d2 and on the doubled-angle vectors, the latter weighted by elongation:
    the axis of a round free space is arbitrary and should not pull the network around."""
    target = encode_targets(labels)
    err = (raw - target) ** 2
    d1, d2 = labels[..., 1], labels[..., 2]
    elong = ((d1 - d2) / (d1 + d2 + 1e-6)).clamp(0, 1)
    w_angle = 0.1 + elong
    return err[..., :3].mean() * 3 / 7 + (err[..., 3:].mean(-1) * w_angle).mean() * 4 / 7


class PewOnly(nn.Module):
    """Ablation input wrappers: blank out one modality so the same network sees only the other."""

    def __init__(self, net: PewNet, keep: str) -> None:
        super().__init__()
        if keep not in ("rgb", "occupancy"):
            raise ValueError("keep must be 'rgb' or 'occupancy'")
        self.net, self.keep = net, keep

    def forward(self, rgb: torch.Tensor, occupancy: torch.Tensor) -> torch.Tensor:
        if self.keep == "rgb":
            occupancy = torch.zeros_like(occupancy)
        else:
            rgb = torch.zeros_like(rgb)
        return self.net(rgb, occupancy)
