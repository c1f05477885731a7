"""Prediction heads: camera (adaLN-modulated refinement trunk), DPT depth, metric scale."""
from __future__ import annotations

from typing import List, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .config import HorizonStreamConfig
from .layers import Block, Mlp

__all__ = ["CameraHead", "DPTHead", "metric_head", "POSE_DIM"]

POSE_DIM = 9  # t (3), quaternion xyzw (4), fov_h, fov_w


def activate_pose(enc: torch.Tensor) -> torch.Tensor:
    """Raw pose encoding [..., 9] → activated: t and the quaternion as they are (the
    quaternion is normalised when it becomes a rotation), field of view through ReLU."""
    return torch.cat([enc[..., :7], F.relu(enc[..., 7:])], dim=-1)


class CameraHead(nn.Module):
    """Camera head over the pose tokens of one frame's W slots.

    Input [G, W, 2C] (pose token 0 of each slot, layer-last cat(frame, global) features);
    `cam_iters` rounds, each: modulate the normed tokens by adaLN (shift, scale, gate from
    the embedded current estimate), run the trunk (self-attention over the W slots), and add
    an MLP update to the 9-d pose encoding. Returns the activated estimate of every round,
    each [G, W, 9]; the last is the prediction.
    """

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        D = 2 * cfg.dim
        self.iters = cfg.cam_iters
        self.trunk = nn.ModuleList(
            Block(D, cfg.cam_heads, cfg.mlp_ratio, cfg.norm_eps, cfg.layerscale_init)
            for _ in range(cfg.cam_depth)
        )
        self.token_norm = nn.LayerNorm(D, eps=cfg.norm_eps)
        self.trunk_norm = nn.LayerNorm(D, eps=cfg.norm_eps)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_DIM))
        self.embed_pose = nn.Linear(POSE_DIM, D)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(D, 3 * D))
        self.adaln_norm = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(D, D // 2, POSE_DIM)

    def forward(self, tokens: torch.Tensor) -> List[torch.Tensor]:
        G, W, D = tokens.shape
        tokens = self.token_norm(tokens)
        pred = None
        out = []
        for _ in range(self.iters):
            cond = self.empty_pose_tokens.expand(G, W, -1) if pred is None else pred.detach()
            # pred accumulates in fp32; without autocast a bf16/fp16 model's Linear needs
            # its own dtype (under autocast this cast is a no-op for the matmul)
            cond = cond.to(self.embed_pose.weight.dtype)
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(cond)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            for blk in self.trunk:
                x = blk(x)
            delta = self.pose_branch(self.trunk_norm(x)).float()
            pred = delta if pred is None else pred + delta
            out.append(activate_pose(pred))
        return out


def metric_head(cfg: HorizonStreamConfig) -> nn.Sequential:
    """2C → hidden → hidden → 1 with ReLU: the log metric scale from the metric token."""
    a, b = cfg.metric_hidden
    return nn.Sequential(nn.Linear(2 * cfg.dim, a), nn.ReLU(), nn.Linear(a, b), nn.ReLU(), nn.Linear(b, 1))


class ResidualConvUnit(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """DPT feature fusion: (+ residual unit of the skip input) → residual unit → 2× (or to
    `size`) bilinear upsampling → 1×1 conv."""

    def __init__(self, ch: int, has_skip: bool):
        super().__init__()
        if has_skip:
            self.resConfUnit1 = ResidualConvUnit(ch)
        self.resConfUnit2 = ResidualConvUnit(ch)
        self.out_conv = nn.Conv2d(ch, ch, 1)

    def forward(self, x, skip=None, size=None):
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Scratch(nn.Module):
    def __init__(self, in_channels: Sequence[int], features: int):
        super().__init__()
        for i, c in enumerate(in_channels, 1):
            setattr(self, f"layer{i}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        self.refinenet1 = FusionBlock(features, True)
        self.refinenet2 = FusionBlock(features, True)
        self.refinenet3 = FusionBlock(features, True)
        self.refinenet4 = FusionBlock(features, False)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(),
                                          nn.Conv2d(32, 2, 1))


class DPTHead(nn.Module):
    """DPT depth head over 4 taps of patch features.

    `forward(taps, h, w, H, W)`: taps 4 × [G, h·w, 2C] → [G, 2, H, W] raw (depth logit,
    confidence logit). Tap resolutions 4×, 2×, 1×, ½× of the patch grid, then fused
    coarse to fine and resized to the image.
    """

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        D, oc = 2 * cfg.dim, cfg.dpt_out_channels
        self.norm = nn.LayerNorm(D, eps=cfg.norm_eps)
        self.projects = nn.ModuleList(nn.Conv2d(D, c, 1) for c in oc)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(oc[0], oc[0], 4, stride=4),
            nn.ConvTranspose2d(oc[1], oc[1], 2, stride=2),
            nn.Identity(),
            nn.Conv2d(oc[3], oc[3], 3, stride=2, padding=1),
        ])
        self.scratch = _Scratch(oc, cfg.dpt_features)

    def forward(self, taps: Sequence[torch.Tensor], h: int, w: int, H: int, W: int) -> torch.Tensor:
        layers = []
        for x, proj, resize in zip(taps, self.projects, self.resize_layers):
            G = x.shape[0]
            x = self.norm(x).transpose(1, 2).reshape(G, -1, h, w)
            layers.append(resize(proj(x)))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i}_rn")(x) for i, x in enumerate(layers, 1))
        p4 = s.refinenet4(l4, size=l3.shape[2:])
        p3 = s.refinenet3(p4, l3, size=l2.shape[2:])
        p2 = s.refinenet2(p3, l2, size=l1.shape[2:])
        p1 = s.refinenet1(p2, l1)
        out = F.interpolate(s.output_conv1(p1), size=(H, W), mode="bilinear", align_corners=True)
        return s.output_conv2(out)
