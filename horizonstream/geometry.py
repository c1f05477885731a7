"""Camera geometry: pose encodings, rotations, and the windowed pose consensus.

Conventions: OpenCV camera axes (x right, y down, z forward); a pose encoding is
[t (3), quaternion xyzw (4), fov_h, fov_w] of a world-to-camera transform
x_cam = R x_world + t. Rotation helpers work in any float dtype; the consensus runs in
float64.
"""
from __future__ import annotations

import math

import numpy as np
import torch

__all__ = [
    "quaternion_to_matrix", "matrix_to_quaternion", "so3_log", "so3_exp",
    "pose_encoding_to_extrinsics", "fov_to_intrinsics", "geodesic_median", "consensus_pose",
]


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """q [..., 4] (x, y, z, w; any norm > 0) → R [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3] → unit quaternion [..., 4] (x, y, z, w) with w ≥ 0.

    Of the four algebraically equal formulas it uses, per matrix, the one whose pivot
    (4 × the largest squared component) is largest, which keeps it accurate at every
    angle, including rotations by π."""
    m = R
    t = torch.stack([
        1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
        1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
    ], -1)  # 4·x², 4·y², 4·z², 4·w²
    cand = torch.stack([
        torch.stack([t[..., 0], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
        torch.stack([m[..., 0, 1] + m[..., 1, 0], t[..., 1], m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], t[..., 2], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], t[..., 3]], -1),
    ], -2)  # row i = 4·q_i·q
    best = t.argmax(-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3] → rotation vector [..., 3] (axis · angle, angle in [0, π])."""
    q = matrix_to_quaternion(R)
    v, w = q[..., :3], q[..., 3]
    s = v.norm(dim=-1)
    angle = 2 * torch.atan2(s, w)
    # angle / sin(angle/2) → 2 as s → 0
    factor = torch.where(s > 1e-12, angle / s.clamp_min(1e-300), torch.full_like(s, 2.0))
    return v * factor.unsqueeze(-1)


def so3_exp(r: torch.Tensor) -> torch.Tensor:
    """Rotation vector [..., 3] → R [..., 3, 3]."""
    angle = r.norm(dim=-1, keepdim=True)
    half = angle / 2
    # sin(half)/angle → 1/2 as angle → 0
    k = torch.where(angle > 1e-12, torch.sin(half) / angle.clamp_min(1e-300), torch.full_like(angle, 0.5))
    return quaternion_to_matrix(torch.cat([r * k, torch.cos(half)], dim=-1))


def pose_encoding_to_extrinsics(enc: torch.Tensor) -> torch.Tensor:
    """enc [..., 9] → world-to-camera [..., 4, 4]."""
    E = torch.zeros(enc.shape[:-1] + (4, 4), dtype=enc.dtype, device=enc.device)
    E[..., :3, :3] = quaternion_to_matrix(enc[..., 3:7])
    E[..., :3, 3] = enc[..., :3]
    E[..., 3, 3] = 1
    return E


def fov_to_intrinsics(fov_h: torch.Tensor, fov_w: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Fields of view (radians) → pinhole K [..., 3, 3], principal point at the centre.
    The fov is clamped to [1e-6, π − 1e-6] so that a degenerate estimate gives a finite K."""
    fov_h = fov_h.clamp(1e-6, math.pi - 1e-6)
    fov_w = fov_w.clamp(1e-6, math.pi - 1e-6)
    K = torch.zeros(fov_h.shape + (3, 3), dtype=fov_h.dtype, device=fov_h.device)
    K[..., 0, 0] = (W / 2) / torch.tan(fov_w / 2)
    K[..., 1, 1] = (H / 2) / torch.tan(fov_h / 2)
    K[..., 0, 2] = W / 2
    K[..., 1, 2] = H / 2
    K[..., 2, 2] = 1
    return K


def _np_log(R: np.ndarray) -> np.ndarray:
    """numpy twin of so3_log for [n, 3, 3] float64 (the consensus runs on a few 3×3
    matrices per frame, where numpy's per-call cost is a tenth of torch's)."""
    m = R
    t = np.stack([1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                  1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2], 1 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]], -1)
    a = np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1)
    sym = np.stack([m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]], -1)
    cand = np.stack([
        np.stack([t[:, 0], sym[:, 0], sym[:, 1], a[:, 0]], -1),
        np.stack([sym[:, 0], t[:, 1], sym[:, 2], a[:, 1]], -1),
        np.stack([sym[:, 1], sym[:, 2], t[:, 2], a[:, 2]], -1),
        np.stack([a[:, 0], a[:, 1], a[:, 2], t[:, 3]], -1),
    ], 1)
    q = cand[np.arange(len(m)), t.argmax(-1)]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    v, w = q[:, :3], q[:, 3]
    sn = np.linalg.norm(v, axis=-1)
    angle = 2 * np.arctan2(sn, w)
    factor = np.where(sn > 1e-12, angle / np.maximum(sn, 1e-300), 2.0)
    return v * factor[:, None]


def _np_exp(r: np.ndarray) -> np.ndarray:
    """Rotation vector [3] → R [3, 3] (Rodrigues)."""
    th = float(np.linalg.norm(r))
    K = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(th) / th) * K + ((1 - np.cos(th)) / th ** 2) * (K @ K)


def geodesic_median(R: torch.Tensor, iters: int = 100, tol: float = 1e-12) -> torch.Tensor:
    """The rotation minimising the sum of geodesic distances to R [n, 3, 3] (Weiszfeld's
    algorithm on SO(3), started at the chordal mean; float64). Robust: with a majority of
    identical rotations it returns that rotation whatever the outliers."""
    if R.shape[0] == 1:
        return R[0].clone()
    Rn = R.detach().cpu().double().numpy()
    U, _, Vh = np.linalg.svd(Rn.sum(0))
    M = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vh))]) @ Vh
    for _ in range(iters):
        v = _np_log(np.swapaxes(M, -1, -2)[None] @ Rn)  # [n, 3] tangent vectors at M
        # a data point at the current estimate has Weiszfeld weight 1/0; clamping it keeps
        # the iteration at that point when it is the median (the usual fix)
        wgt = 1.0 / np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
        step = (wgt[:, None] * v).sum(0) / wgt.sum()
        M = M @ _np_exp(step)
        if np.linalg.norm(step) < tol:
            break
    return torch.from_numpy(M).to(R.dtype)


def consensus_pose(candidates_c2w: torch.Tensor) -> torch.Tensor:
    """Candidates [n, 4, 4] camera-to-world of one frame → [4, 4]: the geodesic median of
    the rotations and the coordinate-wise median of the camera centres."""
    out = torch.eye(4, dtype=candidates_c2w.dtype)
    out[:3, :3] = geodesic_median(candidates_c2w[:, :3, :3])
    out[:3, 3] = torch.quantile(candidates_c2w[:, :3, 3], 0.5, dim=0)
    return out
