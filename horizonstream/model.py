"""HorizonStream: the model, its chunk forward, presets and strict checkpoint loading."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence, Union

import torch
from torch import nn

from .aggregator import Aggregator, AggregatorState
from .config import HorizonStreamConfig, get_preset
from .heads import CameraHead, DPTHead, metric_head
from .temporal import MixerBase

__all__ = ["HorizonStream", "ChunkOutput", "CheckpointMismatchError", "chunk_schedule",
           "normalize_state_dict", "check_images"]

STRIP_PREFIXES = ("module.", "model.", "horizonstream.")
IMAGE_DTYPES = (torch.float32, torch.float16, torch.bfloat16, torch.float64)


class CheckpointMismatchError(ValueError):
    """A state dict whose keys or shapes differ from the model's (strict loading)."""


def chunk_schedule(n_frames: int, window: int, chunk: int) -> List[int]:
    """Chunk lengths for a stream of n_frames: a first chunk of `window` frames, then
    chunks of `chunk` frames, the last one possibly shorter."""
    if n_frames <= 0:
        return []
    out = [min(n_frames, window)]
    rest = n_frames - out[0]
    while rest > 0:
        out.append(min(chunk, rest))
        rest -= out[-1]
    return out


def check_images(images, patch: int, ndim: int, layout: str, device: torch.device) -> torch.Tensor:
    """Validates a frame tensor (floats in [0, 1], 3 channels, sides multiples of the patch
    size, on the model's device) and returns it."""
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"frames must be a torch.Tensor {layout}, got {type(images).__name__}")
    if images.dim() != ndim:
        raise ValueError(f"frames must have shape {layout}, got {list(images.shape)}")
    if images.dtype not in IMAGE_DTYPES:
        hint = " (convert 8-bit images with frames.float() / 255)" if images.dtype == torch.uint8 else ""
        raise TypeError(f"frames must be floating point RGB in [0, 1] (float32, float16, bfloat16 or "
                        f"float64), got {images.dtype}{hint}")
    C, H, W = images.shape[-3:]
    if C != 3:
        raise ValueError(f"frames must have 3 (RGB) channels at dim {ndim - 3} of {layout}, got {C} "
                         f"(shape {list(images.shape)})")
    if H < patch or W < patch or H % patch or W % patch:
        raise ValueError(
            f"frame height and width must be positive multiples of the patch size {patch}, got "
            f"{H}×{W}; prepare frames with horizonstream.preprocess(frames) (long edge to 518, "
            f"centre crop to multiples of {patch}), or crop them yourself, e.g. to "
            f"{max(patch, H // patch * patch)}×{max(patch, W // patch * patch)}")
    if images.device != device:
        raise ValueError(f"frames are on {images.device} but the model is on {device}")
    return images


@dataclass
class ChunkOutput:
    """Raw network outputs for F frames of B streams (one chunk, or a clip's chunks
    concatenated along the frame axis).

    frame_index: int64 [F] absolute frame indices; slot_frame: int64 [F, W] the frame each
    pose slot stands for (−1: none). pose_enc: per refinement round [B, F, W, 9]
    (t, quaternion xyzw, fov_h, fov_w; world-to-camera relative to each frame's own camera,
    t before the metric scale). log_scale, scale: [B, F] (the chunk's value at each of its
    frames). depth: [B, F, H, W] = exp(min(x, max_log_depth)) · scale; depth_unscaled is it
    without the scale; confidence: [B, F, H, W] = 1 + exp(c).
    """

    frame_index: torch.Tensor
    slot_frame: torch.Tensor
    pose_enc: List[torch.Tensor]
    log_scale: torch.Tensor
    depth_unscaled: torch.Tensor
    confidence: torch.Tensor

    @property
    def scale(self) -> torch.Tensor:
        return self.log_scale.exp()

    @property
    def depth(self) -> torch.Tensor:
        return self.depth_unscaled * self.scale[..., None, None]

    @property
    def pose_enc_scaled(self) -> torch.Tensor:
        """The last round's pose encoding with t multiplied by the metric scale."""
        enc = self.pose_enc[-1]
        return torch.cat([enc[..., :3] * self.scale[..., None, None], enc[..., 3:]], dim=-1)

    @staticmethod
    def cat(parts: Sequence["ChunkOutput"]) -> "ChunkOutput":
        if len(parts) == 1:
            return parts[0]
        return ChunkOutput(
            torch.cat([p.frame_index for p in parts]), torch.cat([p.slot_frame for p in parts]),
            [torch.cat(r, dim=1) for r in zip(*[p.pose_enc for p in parts])],
            torch.cat([p.log_scale for p in parts], 1), torch.cat([p.depth_unscaled for p in parts], 1),
            torch.cat([p.confidence for p in parts], 1),
        )


def normalize_state_dict(obj) -> Dict[str, torch.Tensor]:
    """Unwraps {'model': sd}, {'state_dict': sd} or a bare sd and strips the prefixes
    'module.', 'model.', 'horizonstream.' (repeatedly, in any order) from every key."""
    if not isinstance(obj, Mapping):
        raise TypeError(f"a checkpoint must be a dict (a state dict, or one under 'model' / "
                        f"'state_dict'), got {type(obj).__name__}")
    for wrapper in ("model", "state_dict"):
        if wrapper in obj and isinstance(obj[wrapper], Mapping):
            obj = obj[wrapper]
            break
    out = {}
    for key, value in obj.items():
        if not isinstance(key, str):
            raise TypeError(f"checkpoint keys must be strings, got {key!r}")
        stripped = True
        while stripped:
            stripped = False
            for p in STRIP_PREFIXES:
                if key.startswith(p):
                    key, stripped = key[len(p):], True
        if key in out:
            raise CheckpointMismatchError(f"checkpoint has two tensors for {key!r} once prefixes are stripped")
        out[key] = value
    return out


def _listing(title: str, items: List[str], limit: int = 25) -> str:
    shown = "\n".join(f"    {s}" for s in items[:limit])
    more = f"\n    … and {len(items) - limit} more" if len(items) > limit else ""
    return f"  {title} ({len(items)}):\n{shown}{more}"


class HorizonStream(nn.Module):
    """The HorizonStream network (key layout of the released checkpoint).

    Submodules: `agg_regator` (encoder + aggregator), `cam_decoder`, `dpt_decoder`,
    `metric_readout_head`. `backend` ("auto" or "reference") is passed to every op call;
    "auto" runs the compiled kernel of the tensors' device and raises where a build has none.
    """

    def __init__(self, config: HorizonStreamConfig, backend: str = "auto"):
        super().__init__()
        if not isinstance(config, HorizonStreamConfig):
            raise TypeError(f"config must be a HorizonStreamConfig, got {type(config).__name__}")
        self.config = config
        self.agg_regator = Aggregator(config)
        self.cam_decoder = CameraHead(config)
        self.dpt_decoder = DPTHead(config)
        self.metric_readout_head = metric_head(config)
        self.backend = backend
        self.reset_parameters()

    # ---------------------------------------------------------------- construction

    @property
    def backend(self) -> str:
        """"auto" or "reference" when both op families use it, else "attention=…,temporal=…"."""
        a, t = self._backends
        return a if a == t else f"attention={a},temporal={t}"

    @backend.setter
    def backend(self, value: str) -> None:
        self.set_backend(attention=value, temporal=value)

    def set_backend(self, attention: Optional[str] = None, temporal: Optional[str] = None) -> None:
        """Chooses the implementation per op family: `attention` for every local_attention
        call (encoder, frame/global blocks, camera trunk), `temporal` for the temporal
        mixers' recurrences. "auto": the compiled kernel of the tensors' device (raises where
        the build has none); "reference": the plain-PyTorch path."""
        current = getattr(self, "_backends", ("auto", "auto"))
        chosen = (current[0] if attention is None else attention, current[1] if temporal is None else temporal)
        for v in chosen:
            if v not in ("auto", "reference"):
                raise ValueError(f"backend must be 'auto' or 'reference', got {v!r}")
        self._backends = chosen
        for m in self.modules():
            if m is not self and hasattr(m, "backend"):
                m.backend = chosen[1] if isinstance(m, MixerBase) else chosen[0]

    def reset_parameters(self) -> None:
        """Random initialisation: truncated-normal(0.02) Linear weights, zero biases, then the
        module-specific rules (LayerScale, head gates at σ(2), temporal decays, tokens)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for m in self.modules():
            if m is not self and hasattr(m, "reset_parameters") and not isinstance(
                    m, (nn.Linear, nn.LayerNorm, nn.Conv1d, nn.Conv2d, nn.ConvTranspose2d)):
                m.reset_parameters()

    @classmethod
    def from_preset(cls, name: str, *, device=None, backend: str = "auto", **overrides) -> "HorizonStream":
        """An initialised model of preset `name` ("release", "paper", "tiny"); keyword
        overrides change config fields. `device="meta"` builds it without memory."""
        cfg = get_preset(name, **overrides)
        with torch.device(device if device is not None else "cpu"):
            return cls(cfg, backend=backend)

    @classmethod
    def from_checkpoint(cls, path: Union[str, os.PathLike, Mapping], preset: str = "release", *,
                        device="cpu", dtype: torch.dtype = torch.float32, backend: str = "auto",
                        **overrides) -> "HorizonStream":
        """Loads a checkpoint strictly into the layout of `preset`.

        `path`: a file for torch.load (weights_only) or an already loaded dict. Accepts
        {'model': sd}, {'state_dict': sd} or a bare state dict; strips 'module.', 'model.',
        'horizonstream.' key prefixes. Raises CheckpointMismatchError listing missing,
        unexpected and mis-shaped keys. The model is built on the meta device and takes the
        checkpoint's tensors (cast to `dtype`, moved to `device`), so memory holds one copy.
        """
        if isinstance(path, Mapping):
            obj = path
        elif not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"from_checkpoint: path must be a file path or a dict (a state dict, or one "
                            f"under 'model' / 'state_dict'), got {type(path).__name__}")
        else:
            if not os.path.exists(path):
                raise FileNotFoundError(f"checkpoint not found: {path}")
            obj = torch.load(path, map_location="cpu", weights_only=True)
        sd = normalize_state_dict(obj)
        model = cls.from_preset(preset, device="meta", backend=backend, **overrides)
        model.check_state_dict(sd)
        sd = {k: v.to(device=device, dtype=dtype if v.is_floating_point() else v.dtype) for k, v in sd.items()}
        model.load_state_dict(sd, strict=True, assign=True)
        return model

    def check_state_dict(self, sd: Mapping[str, torch.Tensor]) -> None:
        """Raises CheckpointMismatchError unless `sd` has exactly this model's keys and shapes."""
        own = self.state_dict()
        missing = sorted(k for k in own if k not in sd)
        unexpected = sorted(k for k in sd if k not in own)
        bad_shape, not_tensor = [], []
        for k in own:
            if k in sd:
                if not isinstance(sd[k], torch.Tensor):
                    not_tensor.append(f"{k}: {type(sd[k]).__name__}")
                elif tuple(sd[k].shape) != tuple(own[k].shape):
                    bad_shape.append(f"{k}: model {tuple(own[k].shape)}, checkpoint {tuple(sd[k].shape)}")
        if missing or unexpected or bad_shape or not_tensor:
            parts = [f"checkpoint does not match the {self.config.name!r} layout "
                     f"({len(own)} tensors expected, {len(sd)} given):"]
            for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                                 ("mis-shaped keys", bad_shape), ("non-tensor values", not_tensor)):
                if items:
                    parts.append(_listing(title, items))
            raise CheckpointMismatchError("\n".join(parts))

    # ---------------------------------------------------------------- forward

    def new_state(self, window: int = 10) -> AggregatorState:
        """An empty stream state (caches of window − 1 frames)."""
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        return AggregatorState.empty(self.config, window)

    def forward_chunk(self, images: torch.Tensor, state: AggregatorState, chunk_len: int) -> ChunkOutput:
        """Runs one chunk of frames [B, F, 3, H, W] (floats in [0, 1]) from `state`
        (updated in place) and returns its ChunkOutput. The caller chooses the chunk lengths
        (see chunk_schedule); `chunk_len` is the nominal length that sets the temporal RoPE
        offset."""
        cfg = self.config
        param = self.agg_regator.pose_token
        check_images(images, cfg.patch_size, 5, "[B, F, 3, H, W]", param.device)
        images = images.to(param.dtype)
        B, F, _, H, W = images.shape
        last = cfg.depth - 1
        keep = set(cfg.depth_taps) | {last}
        feats, lay, (h, w) = self.agg_regator.forward_chunk(images, state, chunk_len, keep)
        Ni, S, Wn = 1 + h * w, cfg.pose_tokens_per_slot, lay.window
        top = feats[last]  # [B, F, N, 2C]
        cam_tokens = top[:, :, Ni::S][:, :, :Wn]  # pose token 0 of each slot: [B, F, W, 2C]
        pose_enc = [p.view(B, F, Wn, -1) for p in self.cam_decoder(cam_tokens.reshape(B * F, Wn, -1))]
        log_s = self.metric_readout_head(top[:, :, 0].mean(dim=1)).float().squeeze(-1)  # [B]
        taps = [feats[i][:, :, 1:Ni].reshape(B * F, h * w, -1) for i in cfg.depth_taps]
        raw = self.dpt_decoder(taps, h, w, H, W).float().view(B, F, 2, H, W)
        depth = torch.exp(raw[:, :, 0].clamp(max=cfg.max_log_depth))
        conf = 1 + torch.exp(raw[:, :, 1])
        frames = torch.arange(lay.start, lay.start + F)
        return ChunkOutput(frames, lay.slot_src, pose_enc, log_s[:, None].expand(B, F), depth, conf)

    def forward(self, images: torch.Tensor, window: int = 10, chunk: int = 21) -> ChunkOutput:
        """A clip [B, F, 3, H, W] through the chunk schedule from an empty state (the
        training / direct-evaluation path; with autograd enabled, gradients flow through
        the caches and recurrent states from chunk to chunk)."""
        cfg = self.config
        check_images(images, cfg.patch_size, 5, "[B, F, 3, H, W]", self.agg_regator.pose_token.device)
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
        state = self.new_state(window)
        outs, start = [], 0
        for n in chunk_schedule(images.shape[1], window, chunk):
            outs.append(self.forward_chunk(images[:, start:start + n], state, chunk))
            start += n
        return ChunkOutput.cat(outs)
