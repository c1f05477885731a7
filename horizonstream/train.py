"""The paper's training losses and one optimiser step.

Targets come in the scene's normalised units (depth and translations divided by a
per-scene scale); `metric_scale` converts them to metres for the samples whose ground truth
is metric. The network's unscaled outputs are compared with the normalised targets, and the
metric scale head learns the conversion factor, on metric samples only.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import torch
import torch.nn.functional as F

from .geometry import matrix_to_quaternion
from .model import ChunkOutput, HorizonStream

__all__ = ["TrainingTargets", "LossWeights", "window_pose_targets", "horizonstream_losses", "training_step"]


@dataclass
class TrainingTargets:
    """Ground truth for a clip of B streams × F frames.

    camera_to_world [B, F, 4, 4] (normalised units, any world frame); fov [B, F, 2]
    (fov_h, fov_w in radians); depth [B, F, H, W] (normalised units, ≤ 0 where invalid);
    metric_scale [B] (metres per normalised unit); is_metric bool [B].
    """

    camera_to_world: torch.Tensor
    fov: torch.Tensor
    depth: torch.Tensor
    metric_scale: torch.Tensor
    is_metric: torch.Tensor


@dataclass
class LossWeights:
    pose: float = 1.0
    depth: float = 1.0
    scale: float = 1.0
    conf_alpha: float = 0.2  # weight of −log(confidence) in the confidence-weighted depth loss
    round_decay: float = 0.8  # weight of refinement round i of n: decay^(n − 1 − i)


def window_pose_targets(c2w: torch.Tensor, fov: torch.Tensor, slot_frame: torch.Tensor) -> torch.Tensor:
    """The pose encoding each slot should predict: for frame f and slot w standing for s,
    the world-to-camera of s in the coordinates of camera f, E = P_s⁻¹ P_f, as
    [t, quaternion xyzw, fov_h, fov_w]. c2w [B, F, 4, 4], fov [B, F, 2], slot_frame [F, W]
    (frames relative to the clip start; −1 entries get a dummy target) → [B, F, W, 9]."""
    B, Fn = c2w.shape[:2]
    src = slot_frame.clamp(min=0).to(c2w.device)  # [F, W]
    P_s = c2w[:, src]  # [B, F, W, 4, 4]
    P_f = c2w.unsqueeze(2)  # [B, F, 1, 4, 4]
    E = torch.linalg.solve(P_s, P_f.expand_as(P_s))
    q = matrix_to_quaternion(E[..., :3, :3])
    return torch.cat([E[..., :3, 3], q, fov[:, src]], dim=-1)


def horizonstream_losses(out: ChunkOutput, tgt: TrainingTargets,
                         weights: LossWeights = LossWeights()) -> Dict[str, torch.Tensor]:
    """Losses of one clip's outputs: 'pose' (L1 on t, the sign-aligned quaternion and the
    fov, every refinement round, later rounds weighted more), 'depth' (SmoothL1 weighted by
    the predicted confidence c, minus α·log c, over valid pixels), 'scale' (L1 between the
    predicted and true log metric scale, metric samples only; 0 when the batch has none) and
    'total'."""
    start = int(out.frame_index[0])
    slots = out.slot_frame - torch.where(out.slot_frame >= 0, start, 0)
    target = window_pose_targets(tgt.camera_to_world.double(), tgt.fov.double(), slots).float()
    valid = (out.slot_frame >= 0).to(target.device).float()[None, :, :, None]  # [1, F, W, 1]
    n_rounds = len(out.pose_enc)
    pose = 0.0
    for i, pred in enumerate(out.pose_enc):
        q_err = torch.minimum((pred[..., 3:7] - target[..., 3:7]).abs().sum(-1, keepdim=True),
                              (pred[..., 3:7] + target[..., 3:7]).abs().sum(-1, keepdim=True))
        err = torch.cat([(pred[..., :3] - target[..., :3]).abs(), q_err,
                         (pred[..., 7:] - target[..., 7:]).abs()], -1)
        per = (err * valid).sum() / (valid.sum() * err.shape[0])
        pose = pose + weights.round_decay ** (n_rounds - 1 - i) * per

    mask = tgt.depth > 0
    conf = out.confidence
    sl1 = F.smooth_l1_loss(out.depth_unscaled, tgt.depth, reduction="none")
    depth_term = conf * sl1 - weights.conf_alpha * torch.log(conf)
    depth = depth_term[mask].mean() if mask.any() else depth_term.sum() * 0

    metric = tgt.is_metric.to(torch.bool)
    if metric.any():
        log_true = torch.log(tgt.metric_scale.to(out.log_scale.dtype))[:, None].expand_as(out.log_scale)
        scale = (out.log_scale - log_true).abs()[metric].mean()
    else:
        scale = out.log_scale.sum() * 0
    total = weights.pose * pose + weights.depth * depth + weights.scale * scale
    return {"pose": pose, "depth": depth, "scale": scale, "total": total}


def training_step(model: HorizonStream, optimizer: torch.optim.Optimizer, images: torch.Tensor,
                  targets: TrainingTargets, *, window: int = 10, chunk: int = 21,
                  weights: LossWeights = LossWeights(), autocast_dtype: Optional[torch.dtype] = None,
                  max_grad_norm: Optional[float] = 1.0) -> Dict[str, float]:
    """One step: forward of the clip images [B, F, 3, H, W] through the chunk schedule
    (gradients flow through the caches and recurrent states between chunks), the losses,
    backward through every op, optional gradient clipping, optimiser step. Returns the
    losses as floats (and the gradient norm)."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    device_type = images.device.type
    if autocast_dtype is not None:
        with torch.autocast(device_type=device_type, dtype=autocast_dtype):
            out = model(images, window=window, chunk=chunk)
    else:
        out = model(images, window=window, chunk=chunk)
    losses = horizonstream_losses(out, targets, weights)
    losses["total"].backward()
    stats = {k: float(v.detach()) for k, v in losses.items()}
    if max_grad_norm is not None:
        stats["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), max_grad_norm))
    optimizer.step()
    return stats
