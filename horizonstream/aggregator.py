"""The aggregator: frame blocks, global blocks and temporal blocks over one chunk of frames.

Token layout of a frame (N = 1 + P + W·S tokens): the metric readout token, the P patch
tokens in raster order, then W pose slots of S tokens each. The first 1 + P are the frame's
"image tokens". Slot w of frame f stands for frame f − (W − 1) + w; in the first chunk slot
w stands for frame w (so that every slot names a frame that exists). The slot that stands
for the frame itself holds `pose_token[0]`, every other slot `pose_token[1]`.

Attention sets (all through `horizonstream_kernels.local_attention`, 3D RoPE in the op):

- frame block: the image tokens of frame f attend to the image tokens of f; pose slot w of
  f attends to the image tokens of the frame it stands for plus its own S tokens;
- global block: every token of frame f attends to the image tokens of frames f − W + 1 … f
  (those that exist) plus the W·S pose tokens of f.

Both sets are expressed with the op's frame-window rule by giving every (query frame, key
group) pair its own frame id: the keys of a call are gathered from one pool (the cached
frames' image keys, the chunk's image keys, the chunk's pose keys) by an index built once
per chunk. Positions: image tokens (t + 1, y + 1, x + 1) with t the frame's temporal RoPE
index, metric and pose tokens (0, 0, 0) (unrotated). Keys are cached unrotated with their
frame's t; the op rotates them.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np
import torch
from torch import nn

import horizonstream_kernels as hk

from .config import HorizonStreamConfig
from .encoder import DinoEncoder
from .layers import LayerScale, Mlp, match_dtype, storage_nbytes
from .temporal import TemporalBlock, TemporalState

__all__ = ["FrameRing", "AggregatorState", "ChunkLayout", "Aggregator", "temporal_offset"]


def temporal_offset(chunk_index: int, chunk_len: int, period: int) -> int:
    """The release's temporal RoPE offset of a chunk: (chunk_index · chunk_len) mod period
    (0 for the first chunk). Frame j of the chunk gets t = offset + j."""
    return (chunk_index * chunk_len) % period if chunk_index > 0 else 0


class FrameRing:
    """Keys and values of the image tokens of the last `capacity` frames of one layer.

    Storage [B, capacity, Ni, H, D] for k and v, allocated on the first append and never
    resized afterwards. Without autograd, appends overwrite the oldest frames in place (a
    ring); with autograd the storage is rebuilt functionally (same size) so that gradients
    flow into the cached keys of earlier chunks.
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.k: Optional[torch.Tensor] = None
        self.v: Optional[torch.Tensor] = None
        self.start = 0  # slot of the oldest frame
        self.count = 0

    def ordered(self):
        """(k, v) [B, count, Ni, H, D] oldest first, or (None, None) when empty."""
        if self.count == 0:
            return None, None
        if self.count < self.capacity or self.start == 0:
            return self.k[:, self.start:self.start + self.count], self.v[:, self.start:self.start + self.count]
        order = torch.cat([torch.arange(self.start, self.capacity), torch.arange(0, self.start)])
        order = order.to(self.k.device)
        return self.k.index_select(1, order), self.v.index_select(1, order)

    def check_dtype(self, k: torch.Tensor) -> None:
        """Raises if the new keys' dtype differs from the cached ones. Called before the
        cached and new keys meet in torch.cat, which would silently promote them."""
        if self.k is not None and k.dtype != self.k.dtype:
            raise RuntimeError(f"FrameRing: cached keys are {self.k.dtype} but the new keys are "
                               f"{k.dtype}; keep one dtype (autocast setting) per stream, or reset() "
                               "the session to change it")

    def append(self, k: torch.Tensor, v: torch.Tensor) -> None:
        """k, v: [B, F, Ni, H, D]: the newest F frames (only the last `capacity` are kept)."""
        if self.capacity == 0:
            return
        self.check_dtype(k)
        k, v = k[:, -self.capacity:], v[:, -self.capacity:]
        n = k.shape[1]
        if torch.is_grad_enabled() and (k.requires_grad or v.requires_grad):
            ok, ov = self.ordered()
            if ok is not None:
                k, v = torch.cat([ok, k], 1)[:, -self.capacity:], torch.cat([ov, v], 1)[:, -self.capacity:]
            self.k, self.v, self.start, self.count = k, v, 0, k.shape[1]
            return
        if self.k is None or self.k.shape[1] != self.capacity:
            old_k, old_v = self.ordered()
            shape = (k.shape[0], self.capacity) + tuple(k.shape[2:])
            self.k, self.v = k.new_zeros(shape), v.new_zeros(shape)
            self.start, self.count = 0, 0
            if old_k is not None:  # a storage built with autograd: copy it into the ring
                m = old_k.shape[1]
                self.k[:, :m], self.v[:, :m] = old_k.detach(), old_v.detach()
                self.count = m
        write = (self.start + self.count) % self.capacity
        slots = (torch.arange(n) + write) % self.capacity
        slots = slots.to(self.k.device)
        self.k.index_copy_(1, slots, k.detach())
        self.v.index_copy_(1, slots, v.detach())
        new_count = min(self.capacity, self.count + n)
        self.start = (write + n - new_count) % self.capacity
        self.count = new_count

    def tensors(self):
        return (self.k, self.v)

    def nbytes(self) -> int:
        """Bytes of storage kept alive (see `storage_nbytes`)."""
        return storage_nbytes(self.tensors())


@dataclass
class AggregatorState:
    """Everything the aggregator carries between chunks; its size is fixed once the first
    window has been seen: per frame/global block a FrameRing of W − 1 frames, per temporal
    layer its recurrent and conv states, and the temporal RoPE index of the cached frames."""

    window: int
    frame_rings: List[FrameRing]
    global_rings: List[FrameRing]
    temporal: Dict[int, Optional[TemporalState]]
    times: deque  # RoPE t of the cached frames, oldest first (maxlen W − 1)
    frames_seen: int = 0
    chunks_seen: int = 0
    first_len: int = 0

    @classmethod
    def empty(cls, cfg: HorizonStreamConfig, window: int) -> "AggregatorState":
        cap = window - 1
        return cls(window, [FrameRing(cap) for _ in range(cfg.depth)],
                   [FrameRing(cap) for _ in range(cfg.depth)],
                   {i: None for i in cfg.temporal_layers}, deque(maxlen=cap))

    def tensors(self) -> list:
        """Every tensor carried to the next chunk."""
        out = [t for r in self.frame_rings + self.global_rings for t in r.tensors()]
        return out + [t for s in self.temporal.values() if s is not None for t in s.tensors()]

    def nbytes(self) -> int:
        """Bytes of storage the carried tensors keep alive, each storage counted once."""
        return storage_nbytes(self.tensors())


@dataclass
class _CallIndex:
    """The index tensors of one local_attention call (a group of query frames)."""

    frames: slice  # query frames of the chunk
    q_frame: torch.Tensor
    q_pos: torch.Tensor
    k_index: torch.Tensor  # long, into the key pool
    k_frame: torch.Tensor
    k_pos: torch.Tensor


@dataclass
class ChunkLayout:
    """Which frames a chunk holds, what each slot stands for, and the gather indices of
    its attention calls (shared by all layers of the chunk)."""

    start: int  # absolute index of the chunk's first frame
    F: int
    n_cached: int  # frames in the caches before the chunk
    first: bool
    window: int
    times: List[int]  # temporal RoPE index of every pool frame (cached, then chunk)
    slot_src: torch.Tensor  # int64 [F, W]: absolute frame of each slot, −1: none
    current_slot: List[int]
    frame_calls: List[_CallIndex] = field(default_factory=list)
    global_calls: List[_CallIndex] = field(default_factory=list)


class GatedAttention(nn.Module):
    """Attention of the frame and global blocks: qkv, LayerNorm q/k norm per head, a
    head-wise output gate σ(gate_proj(mean-pooled normed input)) and the output proj."""

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        C = cfg.dim
        self.heads, self.head_dim = cfg.heads, cfg.head_dim
        self.gate_bias_init = cfg.gate_bias_init
        self.qkv = nn.Linear(C, 3 * C)
        self.q_norm = nn.LayerNorm(cfg.head_dim, eps=cfg.norm_eps)
        self.k_norm = nn.LayerNorm(cfg.head_dim, eps=cfg.norm_eps)
        self.proj = nn.Linear(C, C)
        self.gate_proj = nn.Linear(C, cfg.heads)

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.gate_proj.weight)
        nn.init.constant_(self.gate_proj.bias, self.gate_bias_init)

    def project(self, xn: torch.Tensor):
        """xn: normed tokens [B, F, N, C] → q, k, v [B, F, N, H, D] and the gate [B, F, H]
        (pooled over each frame's tokens)."""
        B, F, N, C = xn.shape
        q, k, v = self.qkv(xn).view(B, F, N, 3, self.heads, self.head_dim).unbind(3)
        q, k, v = match_dtype(self.q_norm(q), self.k_norm(k), v)
        gate = torch.sigmoid(self.gate_proj(xn.mean(dim=2)))
        return q, k, v, gate


class AggBlock(nn.Module):
    """A frame or global block: norm1 → GatedAttention → ls1, norm2 → MLP → ls2."""

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        C = cfg.dim
        self.norm1 = nn.LayerNorm(C, eps=cfg.norm_eps)
        self.attn = GatedAttention(cfg)
        self.ls1 = LayerScale(C, cfg.layerscale_init)
        self.norm2 = nn.LayerNorm(C, eps=cfg.norm_eps)
        self.mlp = Mlp(C, int(C * cfg.mlp_ratio))
        self.ls2 = LayerScale(C, cfg.layerscale_init)


class Aggregator(nn.Module):
    """Encoder + special tokens + the alternating frame/global blocks (+ temporal blocks).

    `forward_chunk(images, state, chunk_len)` runs one chunk; see `HorizonStream` for the
    chunk schedule.
    """

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        C = cfg.dim
        self.cfg = cfg
        # camera_token / register_token: present in the released checkpoint (VGGT's
        # per-frame special tokens) but not part of HorizonStream's token layout; kept so
        # that the checkpoint loads strictly.
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.enc_registers, C))
        self.pose_token = nn.Parameter(torch.zeros(2, cfg.pose_tokens_per_slot, C))
        self.metric_readout_token = nn.Parameter(torch.zeros(1, 1, C))
        self.patch_embed = DinoEncoder(cfg)
        self.frame_blocks = nn.ModuleList(AggBlock(cfg) for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(AggBlock(cfg) for _ in range(cfg.depth))
        self.global_gla_blocks = nn.ModuleDict({str(i): TemporalBlock(cfg) for i in cfg.temporal_layers})
        self.backend = "auto"
        self.frames_per_call: Optional[int] = None  # None: a whole chunk per call (1 with backend="reference")
        self._layout_cache: Dict[tuple, tuple] = {}

    def reset_parameters(self) -> None:
        for p in (self.camera_token, self.register_token, self.metric_readout_token):
            nn.init.normal_(p, std=1e-6)
        nn.init.normal_(self.pose_token, std=0.02)

    # ---------------------------------------------------------------- layout and indices

    def layout(self, state: AggregatorState, F: int, chunk_len: int, h: int, w: int, device) -> ChunkLayout:
        """The chunk's slot table and gather indices. The indices depend only on relative
        quantities (cached frames, chunk length, grid, the pool frames' RoPE t), so they
        are cached: a stream reuses a handful of layouts (chunk=1 cycles through
        `rope_period` temporal offsets)."""
        cfg, W = self.cfg, state.window
        first = state.chunks_seen == 0
        start, nc = state.frames_seen, len(state.times)
        off = temporal_offset(state.chunks_seen, chunk_len, cfg.rope_period)
        times = list(state.times) + [off + j for j in range(F)]
        first_len = F if first else state.first_len
        src = np.full((F, W), -1, dtype=np.int64)
        for j in range(F):
            if first:
                src[j, :first_len] = np.arange(min(W, first_len))
            else:
                src[j] = start + j - (W - 1) + np.arange(W)
        current = [start + j if first else W - 1 for j in range(F)]
        lay = ChunkLayout(start, F, nc, first, W, times, torch.from_numpy(src), current)
        per_call = self.frames_per_call or (1 if self.backend == "reference" else F)
        if not first and nc != W - 1:
            raise RuntimeError(f"a stream whose first chunk had {nc} < window = {W} frames cannot go on "
                               "(its slots would stand for frames before the stream); start a new state")
        key = (first, F, nc, h, w, W, tuple(times), per_call, str(device))
        calls = self._layout_cache.get(key)
        if calls is None:
            calls = self._build_calls(src - start + nc, src >= 0, nc, F, W, h, w, times, per_call, device)
            if len(self._layout_cache) >= 64:
                self._layout_cache.pop(next(iter(self._layout_cache)))
            self._layout_cache[key] = calls
        lay.frame_calls, lay.global_calls = calls
        return lay

    def _build_calls(self, src_pool, src_ok, nc, F, W, h, w, times, per_call, device):
        """Gather indices of every local_attention call of a chunk (numpy, then one copy to
        the device per tensor). src_pool [F, W]: pool frame of each slot (src_ok: exists)."""
        S = self.cfg.pose_tokens_per_slot
        Ni = 1 + h * w
        pose_base = (nc + F) * Ni
        ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        grid = np.stack([ys.reshape(-1) + 1, xs.reshape(-1) + 1], 1)

        def img_pos(b):  # [Ni, 3]: metric token at (0, 0, 0), patches at (t+1, y+1, x+1)
            p = np.zeros((Ni, 3), dtype=np.int64)
            p[1:, 0] = times[b] + 1
            p[1:, 1:] = grid
            return p

        pos_cache = [img_pos(b) for b in range(nc + F)]
        zeros_pose = np.zeros((W * S, 3), dtype=np.int64)
        ar_img, ar_s, ar_ws = np.arange(Ni), np.arange(S), np.arange(W * S)
        slot_of_pose = np.repeat(np.arange(W), S)

        def tensor(parts, dtype):
            return torch.from_numpy(np.concatenate(parts)).to(device=device, dtype=dtype)

        frame_calls, global_calls = [], []
        for g0 in range(0, F, per_call):
            g1 = min(F, g0 + per_call)
            fq = ([], [], [], [], [])  # q ids, q pos, k index, k ids, k pos
            gq = ([], [], [], [], [])
            for j in range(g0, g1):
                b = nc + j
                # ids (j − g0)·(W + 1) + group keep the frames of one call apart
                base = (j - g0) * (W + 1)
                qpos = np.concatenate([pos_cache[b], zeros_pose])
                # frame block: group 0 = the frame's image tokens, group 1 + s = slot s
                fq[0].append(np.concatenate([np.full(Ni, base), base + 1 + slot_of_pose]))
                fq[1].append(qpos)
                k_idx, k_ids, k_pos = [b * Ni + ar_img], [np.full(Ni, base)], [pos_cache[b]]
                for s in range(W):
                    if src_ok[j, s]:
                        bs = int(src_pool[j, s])
                        k_idx.append(bs * Ni + ar_img); k_ids.append(np.full(Ni, base + 1 + s))
                        k_pos.append(pos_cache[bs])
                    k_idx.append(pose_base + (j * W + s) * S + ar_s)
                    k_ids.append(np.full(S, base + 1 + s)); k_pos.append(zeros_pose[:S])
                fq[2].extend(k_idx); fq[3].extend(k_ids); fq[4].extend(k_pos)
                # global block: query id base + W sees ids base + 1 … base + W (window W)
                gq[0].append(np.full(Ni + W * S, base + W))
                gq[1].append(qpos)
                for bb in range(max(0, b - W + 1), b + 1):
                    gq[2].append(bb * Ni + ar_img); gq[3].append(np.full(Ni, base + W - (b - bb)))
                    gq[4].append(pos_cache[bb])
                gq[2].append(pose_base + j * W * S + ar_ws)
                gq[3].append(np.full(W * S, base + W)); gq[4].append(zeros_pose)
            for parts, out in ((fq, frame_calls), (gq, global_calls)):
                out.append(_CallIndex(slice(g0, g1), tensor(parts[0], torch.int32), tensor(parts[1], torch.int32),
                                      tensor(parts[2], torch.long), tensor(parts[3], torch.int32),
                                      tensor(parts[4], torch.int32)))
        return frame_calls, global_calls

    # ---------------------------------------------------------------- blocks

    def _attention_block(self, blk: AggBlock, x, ring: FrameRing, calls: List[_CallIndex],
                         window: int, Ni: int):
        """One frame or global block over the chunk x [B, F, N, C]; appends the chunk's image
        keys/values to `ring`."""
        B, F, N, C = x.shape
        cfg = self.cfg
        q, k, v, gate = blk.attn.project(blk.norm1(x))
        ring.check_dtype(k)
        ck, cv = ring.ordered()
        pieces_k = [k[:, :, :Ni].flatten(1, 2), k[:, :, Ni:].flatten(1, 2)]
        pieces_v = [v[:, :, :Ni].flatten(1, 2), v[:, :, Ni:].flatten(1, 2)]
        if ck is not None:
            pieces_k.insert(0, ck.flatten(1, 2))
            pieces_v.insert(0, cv.flatten(1, 2))
        pool_k, pool_v = torch.cat(pieces_k, 1), torch.cat(pieces_v, 1)
        outs = []
        for call in calls:
            fr = call.frames
            nf = fr.stop - fr.start
            qc = q[:, fr].flatten(1, 2)
            g = gate[:, fr].repeat_interleave(N, dim=1)  # [B, nf·N, H]
            o = hk.local_attention(
                qc, pool_k.index_select(1, call.k_index), pool_v.index_select(1, call.k_index),
                q_frame=call.q_frame, k_frame=call.k_frame, window=window, q_pos=call.q_pos,
                k_pos=call.k_pos, rope_sections=cfg.rope_sections, rope_base=cfg.rope_base,
                head_gate=g, backend=self.backend,
            )
            outs.append(o.reshape(B, nf, N, C))
        o = outs[0] if len(outs) == 1 else torch.cat(outs, 1)
        ring.append(k[:, :, :Ni], v[:, :, :Ni])
        x = x + blk.ls1(blk.attn.proj(o))
        return x + blk.ls2(blk.mlp(blk.norm2(x)))

    def frame_tokens(self, patches: torch.Tensor, lay: ChunkLayout) -> torch.Tensor:
        """patches [B, F, P, C] → tokens [B, F, 1 + P + W·S, C]."""
        B, F, P, C = patches.shape
        W, S = lay.window, self.cfg.pose_tokens_per_slot
        metric = self.metric_readout_token.to(patches.dtype).expand(B, F, 1, C)
        cur = torch.tensor(lay.current_slot, device=patches.device)
        is_cur = (torch.arange(W, device=patches.device).unsqueeze(0) == cur.unsqueeze(1))  # [F, W]
        pt = self.pose_token.to(patches.dtype)
        pose = torch.where(is_cur.view(F, W, 1, 1), pt[0].view(1, 1, S, C), pt[1].view(1, 1, S, C))
        pose = pose.reshape(1, F, W * S, C).expand(B, -1, -1, -1)
        return torch.cat([metric, patches, pose], dim=2)

    def forward_chunk(self, images: torch.Tensor, state: AggregatorState, chunk_len: int,
                      keep_layers) -> tuple:
        """Runs one chunk.

        Args:
            images: [B, F, 3, H, W] in [0, 1], H and W multiples of the patch size.
            state: the stream's AggregatorState (updated: caches, temporal states, counters).
            chunk_len: the nominal chunk length (for the temporal RoPE offset).
            keep_layers: layer indices whose cat(frame, global) features to return.
        Returns:
            (features {layer: [B, F, N, 2C]}, ChunkLayout, (h, w) patch grid).
        """
        B, F, _, H, W_img = images.shape
        cfg = self.cfg
        h, w = H // cfg.patch_size, W_img // cfg.patch_size
        Ni = 1 + h * w
        patches = self.patch_embed(images.reshape(B * F, 3, H, W_img)).view(B, F, h * w, -1)
        lay = self.layout(state, F, chunk_len, h, w, images.device)
        x = self.frame_tokens(patches, lay)
        N = x.shape[2]
        feats = {}
        for i in range(cfg.depth):
            x = self._attention_block(self.frame_blocks[i], x, state.frame_rings[i], lay.frame_calls, 1, Ni)
            frame_out = x
            if i in state.temporal:
                y, state.temporal[i] = self.global_gla_blocks[str(i)](x.reshape(B, F * N, -1), state.temporal[i])
                x = y.view(B, F, N, -1)
            x = self._attention_block(self.global_blocks[i], x, state.global_rings[i], lay.global_calls,
                                      lay.window, Ni)
            if i in keep_layers:
                feats[i] = torch.cat([frame_out, x], dim=-1)
        if lay.first:
            state.first_len = F
        state.times.extend(lay.times[lay.n_cached:])
        state.frames_seen += F
        state.chunks_seen += 1
        return feats, lay, (h, w)
