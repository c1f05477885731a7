"""DINOv2-style ViT encoder with register tokens (key prefix `agg_regator.patch_embed.`)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import HorizonStreamConfig
from .layers import Block

__all__ = ["PatchEmbed", "DinoEncoder"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchEmbed(nn.Module):
    """Non-overlapping p×p patches → tokens: Conv2d(3, C, p, stride p)."""

    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [N, 3, H, W] → [N, (H/p)·(W/p), C] in raster order."""
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoEncoder(nn.Module):
    """ViT/14 with a cls token, register tokens and a learned position embedding that is
    bicubically resized to any patch grid.

    `forward(images [N, 3, H, W] in [0, 1]) -> [N, P, C]`: the final-norm patch tokens,
    P = (H/14)·(W/14), raster order. The ImageNet normalisation happens here.
    """

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        C = cfg.dim
        self.patch = cfg.patch_size
        self.grid = cfg.enc_pos_grid
        self.interp_offset, self.interp_antialias = cfg.enc_interp_offset, cfg.enc_interp_antialias
        self.patch_embed = PatchEmbed(cfg.patch_size, C)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.enc_registers, C))
        # unused at inference (DINOv2's masked-image-modelling token); kept so that the
        # released checkpoint loads strictly
        self.mask_token = nn.Parameter(torch.zeros(1, C))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.enc_pos_grid ** 2, C))
        self.blocks = nn.ModuleList(
            Block(C, cfg.enc_heads, cfg.mlp_ratio, cfg.enc_norm_eps, cfg.enc_layerscale_init)
            for _ in range(cfg.enc_depth)
        )
        self.norm = nn.LayerNorm(C, eps=cfg.enc_norm_eps)

    def reset_parameters(self) -> None:
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)
        nn.init.zeros_(self.mask_token)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)

    def position_embedding(self, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        """[1, 1 + h·w, C]: the cls embedding and the learned M×M patch grid resized to h×w
        (h rows, w columns of patches), DINOv2's `interpolate_pos_encoding`:

        - the grid is returned unchanged when h = w = M (DINOv2 tests "as many patches as
          trained and a square image", the same thing for sides that are multiples of 14);
        - otherwise bicubic resizing in fp32 (align_corners=False), anti-aliased when
          `enc_interp_antialias` (it matters when a side shrinks, e.g. 518×378 → 37×27).
          With `enc_interp_offset` = 0 (the release) the output size is given directly;
          with an offset o > 0 (DINOv2's class default 0.1) the resize is by the scale
          factors ((h + o)/M, (w + o)/M), so that the sampling positions are those of the
          scale, not of the size, and the output must come out h×w.
        """
        cls_pos, grid_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        M = self.grid
        if (h, w) == (M, M):
            return self.pos_embed.to(dtype)
        C = grid_pos.shape[-1]
        g = grid_pos.float().reshape(1, M, M, C).permute(0, 3, 1, 2)
        if self.interp_offset:
            o = self.interp_offset
            g = F.interpolate(g, scale_factor=((h + o) / M, (w + o) / M), mode="bicubic",
                              align_corners=False, antialias=self.interp_antialias)
            if tuple(g.shape[-2:]) != (h, w):
                raise RuntimeError(f"position embedding resized to {tuple(g.shape[-2:])} instead of "
                                   f"{(h, w)} (interpolation offset {o})")
        else:
            g = F.interpolate(g, size=(h, w), mode="bicubic", align_corners=False,
                              antialias=self.interp_antialias)
        grid_pos = g.permute(0, 2, 3, 1).reshape(1, h * w, C)
        return torch.cat([cls_pos.float(), grid_pos], dim=1).to(dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        N, _, H, W = images.shape
        h, w = H // self.patch, W // self.patch
        # constants made here rather than buffers: a model materialised from a checkpoint
        # with load_state_dict(assign=True) has no non-persistent buffers to fill
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        x = (images - mean) / std
        x = self.patch_embed(x)  # [N, P, C]
        cls = self.cls_token.expand(N, -1, -1).to(x.dtype)
        x = torch.cat([cls, x], dim=1)
        x = x + self.position_embedding(h, w, x.dtype)
        regs = self.register_tokens.expand(N, -1, -1).to(x.dtype)
        x = torch.cat([x[:, :1], regs, x[:, 1:]], dim=1)  # cls, registers, patches
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x[:, 1 + self.register_tokens.shape[1]:]
