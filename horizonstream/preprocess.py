"""Input preparation: arbitrary RGB frames → the size the release was trained on.

model.md: "Long edge resized to 518, each side centre-cropped to a multiple of 14 (patch
size)". `preprocess` does exactly that, on whatever device the frames are on.
"""
from __future__ import annotations

from typing import Sequence, Tuple, Union

import torch
import torch.nn.functional as F

__all__ = ["preprocess", "preprocessed_size"]


def preprocessed_size(height: int, width: int, long_edge: int = 518, patch: int = 14) -> Tuple[Tuple[int, int], Tuple[int, int]]:
    """((resized h, w), (cropped h, w)) for a height×width frame: the long edge scaled to
    `long_edge` (the other side rounded to the nearest pixel), then each side cut down to a
    multiple of `patch`. E.g. 480×640 → (388, 518) → (378, 518); 1080×1920 → (291, 518) →
    (280, 518). (Python's round: halves go to the even integer, as in dust3r-style loaders.)"""
    if height < 1 or width < 1:
        raise ValueError(f"frame size must be positive, got {height}×{width}")
    s = long_edge / max(height, width)
    rh, rw = max(1, round(height * s)), max(1, round(width * s))
    ch, cw = rh // patch * patch, rw // patch * patch
    if ch == 0 or cw == 0:
        raise ValueError(f"a {height}×{width} frame resized to {rh}×{rw} has a side shorter than the "
                         f"patch size {patch}; its aspect ratio is too extreme")
    return (rh, rw), (ch, cw)


def preprocess(frames: Union[torch.Tensor, Sequence[torch.Tensor]], long_edge: int = 518,
               patch: int = 14) -> torch.Tensor:
    """Frames of any size → model input.

    Args:
        frames: [3, H, W] or [F, 3, H, W] (or a list of [3, H, W] of one size), RGB, either
            floats in [0, 1] or uint8 in [0, 255].
        long_edge: target length of the longer side (518 for the release).
        patch: the patch size; both output sides are multiples of it.
    Returns:
        float32 [F, 3, h, w] in [0, 1] on the input's device (a [3, H, W] input gives F = 1),
        with h, w = `preprocessed_size(H, W)[1]`: the long edge resized to `long_edge` by
        anti-aliased bicubic interpolation (clamped back to [0, 1]: bicubic overshoots near
        edges), then the centre crop whose sides are the largest multiples of `patch`
        (an odd excess loses its extra pixel at the bottom/right).

    The resize is close to, not bit-identical with, PIL's LANCZOS/BICUBIC resizing that
    dust3r-style loaders use; the difference is far below the model's input noise.
    """
    if isinstance(frames, (list, tuple)):
        if not frames:
            raise ValueError("preprocess: empty list of frames")
        sizes = {tuple(f.shape) for f in frames if isinstance(f, torch.Tensor)}
        if len(sizes) != 1 or not all(isinstance(f, torch.Tensor) for f in frames):
            raise ValueError(f"preprocess: a list must hold tensors [3, H, W] of one size, got sizes {sorted(sizes)}")
        frames = torch.stack(list(frames))
    if not isinstance(frames, torch.Tensor):
        raise TypeError(f"preprocess: frames must be a torch.Tensor [F, 3, H, W], got {type(frames).__name__}")
    if frames.dim() == 3:
        frames = frames.unsqueeze(0)
    if frames.dim() != 4 or frames.shape[1] != 3:
        raise ValueError(f"preprocess: frames must have shape [F, 3, H, W] or [3, H, W], got {list(frames.shape)}")
    if frames.dtype == torch.uint8:
        x = frames.float() / 255
    elif frames.is_floating_point():
        x = frames.float()
    else:
        raise TypeError(f"preprocess: frames must be uint8 or floating point, got {frames.dtype}")
    if isinstance(long_edge, bool) or not isinstance(long_edge, int) or long_edge < patch:
        raise ValueError(f"preprocess: long_edge must be an int >= the patch size {patch}, got {long_edge!r}")
    H, W = x.shape[-2:]
    (rh, rw), (ch, cw) = preprocessed_size(H, W, long_edge, patch)
    if (rh, rw) != (H, W):
        x = F.interpolate(x, size=(rh, rw), mode="bicubic", align_corners=False, antialias=True).clamp_(0, 1)
    top, left = (rh - ch) // 2, (rw - cw) // 2
    return x[:, :, top:top + ch, left:left + cw].contiguous()
