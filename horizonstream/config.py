"""Model configuration: one dataclass, three presets (`release`, `paper`, `tiny`).

The `release` preset reproduces the tensor layout of the public HorizonStream checkpoint
(../shared/data/release_state_dict.tsv); `paper` is the same network with the paper's
Geometric Linear Attention (additive write, channel-wise sigmoid decay) as its temporal
mixer; `tiny` is a few narrow layers for tests, CI and CPU demos.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Tuple

__all__ = ["HorizonStreamConfig", "PRESETS", "get_preset"]

TEMPORAL_KINDS = ("gated_delta", "gla")


@dataclass(frozen=True)
class HorizonStreamConfig:
    """Every architectural size of HorizonStream.

    Widths: the encoder width must equal the aggregator width (the release feeds DINOv2's
    normalised patch tokens straight into the aggregator, without a projection); heads see
    cat(frame, global) features of width 2·dim.
    """

    name: str = "release"
    temporal: str = "gated_delta"  # "gated_delta" (release, kernels.md §2) or "gla" (paper, §1)

    # DINOv2 encoder
    patch_size: int = 14
    enc_depth: int = 24
    enc_heads: int = 16
    enc_registers: int = 4
    enc_pos_grid: int = 37  # pos_embed covers a 37×37 patch grid (518 px) + the cls token
    enc_norm_eps: float = 1e-6
    enc_layerscale_init: float = 1e-5
    # position-embedding resize (DINOv2's interpolate_pos_encoding): the release builds its
    # DINOv2 as VGGT does, with interpolate_offset=0.0 (resize to the exact grid size) and
    # interpolate_antialias=True; DINOv2's class defaults would be 0.1 and False
    enc_interp_offset: float = 0.0
    enc_interp_antialias: bool = True

    # aggregator
    dim: int = 1024
    depth: int = 24
    heads: int = 16
    mlp_ratio: float = 4.0
    norm_eps: float = 1e-5  # not stated by model.md; VGGT's nn.LayerNorm default
    layerscale_init: float = 0.01
    gate_bias_init: float = 2.0
    temporal_layers: Tuple[int, ...] = (4, 11, 17, 23)
    pose_tokens_per_slot: int = 32
    rope_sections: Tuple[int, int, int] = (21, 21, 22)
    rope_base: float = 100.0
    rope_period: int = 21  # temporal RoPE index offset = (chunk_index · chunk_len) mod this

    # temporal mixer (both kinds)
    conv_size: int = 4
    low_rank: int = 64  # f_proj / g_proj bottleneck
    gla_gamma_bias_init: float = 6.0  # paper: b_γ high, so that γ = σ(b_γ) ≈ 0.9975 at init

    # camera head
    cam_depth: int = 4
    cam_heads: int = 16
    cam_iters: int = 4

    # depth (DPT) head and metric scale head
    depth_taps: Tuple[int, ...] = (4, 11, 17, 23)
    dpt_features: int = 256
    dpt_out_channels: Tuple[int, int, int, int] = (256, 512, 1024, 1024)
    metric_hidden: Tuple[int, int] = (256, 128)
    max_log_depth: float = 6.9

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ValueError(f"HorizonStreamConfig({self.name!r}): {msg}")

        if self.temporal not in TEMPORAL_KINDS:
            bad(f"temporal must be one of {TEMPORAL_KINDS}, got {self.temporal!r}")
        for name in ("dim", "heads", "depth", "enc_depth", "enc_heads", "patch_size",
                     "pose_tokens_per_slot", "conv_size", "low_rank", "cam_depth", "cam_heads",
                     "cam_iters", "dpt_features", "rope_period", "enc_pos_grid"):
            if int(getattr(self, name)) < 1:
                bad(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.enc_interp_offset >= 0:
            bad(f"enc_interp_offset must be >= 0, got {self.enc_interp_offset}")
        if self.dim % self.heads:
            bad(f"dim {self.dim} is not divisible by heads {self.heads}")
        if self.dim % self.enc_heads:
            bad(f"dim {self.dim} is not divisible by enc_heads {self.enc_heads}")
        if (2 * self.dim) % self.cam_heads:
            bad(f"2·dim {2 * self.dim} is not divisible by cam_heads {self.cam_heads}")
        if sum(self.rope_sections) != self.head_dim:
            bad(f"rope_sections {self.rope_sections} must sum to the head dim {self.head_dim}")
        for name in ("temporal_layers", "depth_taps"):
            layers = getattr(self, name)
            if any(not 0 <= i < self.depth for i in layers) or len(set(layers)) != len(layers):
                bad(f"{name} must be distinct layer indices in [0, {self.depth}), got {layers}")
        if len(self.depth_taps) != 4 or len(self.dpt_out_channels) != 4:
            bad("the DPT head takes exactly 4 taps and 4 out-channel sizes")

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    def replace(self, **changes) -> "HorizonStreamConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


RELEASE = HorizonStreamConfig()

PAPER = RELEASE.replace(name="paper", temporal="gla")

TINY = HorizonStreamConfig(
    name="tiny",
    temporal="gated_delta",
    enc_depth=2,
    enc_heads=2,
    enc_pos_grid=4,
    dim=64,
    depth=4,
    heads=2,
    temporal_layers=(1, 3),
    pose_tokens_per_slot=2,
    rope_sections=(10, 11, 11),
    low_rank=8,
    cam_depth=2,
    cam_heads=2,
    cam_iters=4,
    depth_taps=(0, 1, 2, 3),
    dpt_features=16,
    dpt_out_channels=(8, 16, 32, 32),
    metric_hidden=(16, 8),
)

PRESETS = {"release": RELEASE, "paper": PAPER, "tiny": TINY}


def get_preset(name: str, **overrides) -> HorizonStreamConfig:
    """The preset `name` ("release", "paper", "tiny"), with optional field overrides
    (e.g. `get_preset("tiny", temporal="gla")`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[name]
    return cfg.replace(**overrides) if overrides else cfg
