"""Input checks shared by the public ops (kernels.md §5).

Every failure is a TypeError (wrong kind or dtype) or ValueError (wrong shape, value or
device) whose message names the op, the argument, what was expected and what was received.
"""
from __future__ import annotations

import math
import numbers
from typing import Optional, Sequence

import torch

FLOAT_DTYPES = (torch.float32, torch.bfloat16, torch.float16, torch.float64)


def _shape(x: torch.Tensor) -> list[int]:
    return list(x.shape)


def expect_tensor(op: str, name: str, x) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{op}: argument '{name}' must be a torch.Tensor, got {type(x).__name__}")
    return x


def expect_ndim(op: str, name: str, x: torch.Tensor, ndim: int, layout: str) -> None:
    if x.dim() != ndim:
        raise ValueError(
            f"{op}: argument '{name}' must be {ndim}-D {layout}, got shape {_shape(x)}"
        )


def expect_shape(op: str, name: str, x: torch.Tensor, shape: Sequence[int], layout: str) -> None:
    if list(x.shape) != list(shape):
        raise ValueError(
            f"{op}: argument '{name}' must have shape {layout} = {list(shape)}, got {_shape(x)}"
        )


def expect_float_dtype(op: str, name: str, x: torch.Tensor, allowed=FLOAT_DTYPES) -> None:
    if x.dtype not in allowed:
        names = ", ".join(str(d).replace("torch.", "") for d in allowed)
        raise TypeError(f"{op}: argument '{name}' must have dtype in ({names}), got {x.dtype}")


def expect_same_device(op: str, name: str, x: torch.Tensor, ref: torch.Tensor, ref_name: str) -> None:
    if x.device != ref.device:
        raise ValueError(
            f"{op}: argument '{name}' is on {x.device}, expected {ref.device} like '{ref_name}'"
        )


def resolve_scale(op: str, scale, head_dim: int) -> float:
    if scale is None:
        return head_dim ** -0.5
    if isinstance(scale, bool) or not isinstance(scale, numbers.Real):
        raise TypeError(f"{op}: argument 'scale' must be a float or None, got {type(scale).__name__}")
    scale = float(scale)
    if not math.isfinite(scale):
        raise ValueError(f"{op}: argument 'scale' must be finite, got {scale}")
    return scale


def check_cu_seqlens(op: str, cu_seqlens, batch: int, seq_len: int, ref: torch.Tensor) -> torch.Tensor:
    """Validates varlen offsets [N + 1] and returns them as int64."""
    cu = expect_tensor(op, "cu_seqlens", cu_seqlens)
    if cu.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"{op}: argument 'cu_seqlens' must have dtype int64 (or int32), got {cu.dtype}")
    if cu.dim() != 1 or cu.numel() < 2:
        raise ValueError(
            f"{op}: argument 'cu_seqlens' must be 1-D [N + 1] with N >= 1, got shape {_shape(cu)}"
        )
    expect_same_device(op, "cu_seqlens", cu, ref, "q")
    if batch != 1:
        raise ValueError(
            f"{op}: argument 'cu_seqlens' requires B == 1 (sequences packed along T), got B = {batch}"
        )
    cu = cu.to(torch.int64)
    # Value checks read the tensor; under torch.compile they would break the graph, so the
    # traced graph trusts the caller (the eager call of the same code checks them).
    if not torch.compiler.is_compiling():
        if int(cu[0]) != 0:
            raise ValueError(f"{op}: argument 'cu_seqlens' must start at 0, got {int(cu[0])}")
        if int(cu[-1]) != seq_len:
            raise ValueError(
                f"{op}: argument 'cu_seqlens' must end at T = {seq_len}, got {int(cu[-1])}"
            )
        if bool((cu[1:] < cu[:-1]).any()):
            raise ValueError(f"{op}: argument 'cu_seqlens' must be non-decreasing, got {cu.tolist()}")
    return cu.contiguous()


def check_state(op: str, name: str, state, shape: Sequence[int], q: torch.Tensor) -> torch.Tensor:
    state = expect_tensor(op, name, state)
    allowed = (torch.float32, torch.float64) if q.dtype == torch.float64 else (torch.float32,)
    expect_float_dtype(op, name, state, allowed)
    expect_ndim(op, name, state, 4, "[N, H, K, V]")
    expect_shape(op, name, state, shape, "[N, H, K, V]")
    expect_same_device(op, name, state, q, "q")
    return state


def check_gates_nonpositive(op: str, name: str, g: torch.Tensor) -> None:
    """check_gates=True: every gate must be <= 0 (NaN fails too)."""
    ok = (g <= 0).all()
    if torch.compiler.is_compiling():
        # A Python branch on tensor data cannot be traced; the assert runs inside the graph.
        torch._assert_async(ok, f"{op}: argument '{name}' must be <= 0 (check_gates=True)")
        return
    if not bool(ok):
        worst = float(g[~(g <= 0)].max())  # NaN if any gate is NaN
        raise ValueError(
            f"{op}: argument '{name}' must be <= 0 (log-space decay) when check_gates=True, "
            f"got max {worst:g}; positive gates make the state grow without bound"
        )


def reject_fla_options(op: str, **options) -> None:
    """fla keywords an op accepts only at their defaults (None / False): anything else is a
    layout or mode the op does not have."""
    for name, value in options.items():
        if value is not None and value is not False:
            raise NotImplementedError(f"{op}: fla's option {name}={value!r} is not supported")


def state_as_kv(op: str, state: Optional[torch.Tensor], v_first: bool) -> Optional[torch.Tensor]:
    """fla's `state_v_first=True`: a caller's [.., V, K] state as the ops' [.., K, V] (a view;
    the ops copy what they keep)."""
    if not isinstance(v_first, bool):
        raise TypeError(f"{op}: argument 'state_v_first' must be a bool, got {type(v_first).__name__}")
    if not v_first or state is None:
        return state
    expect_tensor(op, "initial_state", state)
    expect_ndim(op, "initial_state", state, 4, "[N, H, V, K] (state_v_first=True)")
    return state.transpose(-1, -2)


def state_from_kv(state: Optional[torch.Tensor], v_first: bool) -> Optional[torch.Tensor]:
    """The ops' [.., K, V] state in the caller's layout ([.., V, K], contiguous, with
    state_v_first=True)."""
    return state.transpose(-1, -2).contiguous() if v_first and state is not None else state


def time_reversed(xs, cu_seqlens: Optional[torch.Tensor]):
    """xs ([B, T, ...] each) with time reversed inside every sequence (the whole T, or each
    cu_seqlens segment): fla's `reverse=True` runs the recurrence from the last token of a
    sequence to its first, which is the forward recurrence over the reversed tokens. The
    index is its own inverse, so the same call maps the outputs back."""
    T = xs[0].shape[1]
    device = xs[0].device
    t = torch.arange(T, device=device)
    if cu_seqlens is None:
        index = T - 1 - t
    else:
        cu = cu_seqlens.to(device=device, dtype=torch.int64)
        seq = torch.searchsorted(cu[1:], t, right=True)
        index = cu[seq] + cu[seq + 1] - 1 - t
    return [x.index_select(1, index) for x in xs]


def check_gla_inputs(
    op: str,
    q,
    k,
    v,
    g,
    scale,
    initial_state,
    cu_seqlens,
    check_gates: bool,
    g_name: str = "g",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, float, Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Validates the arguments of the gated-linear-attention ops and makes them contiguous.

    Returns (q, k, v, g, scale, initial_state, cu_seqlens) ready for a kernel.
    """
    for name, x in (("q", q), ("k", k), ("v", v), (g_name, g)):
        expect_tensor(op, name, x)
    expect_ndim(op, "q", q, 4, "[B, T, H, K]")
    B, T, H, K = q.shape
    expect_ndim(op, "k", k, 4, "[B, T, H, K]")
    expect_shape(op, "k", k, q.shape, "[B, T, H, K] (as q)")
    expect_ndim(op, "v", v, 4, "[B, T, H, V]")
    if list(v.shape[:3]) != [B, T, H]:
        raise ValueError(
            f"{op}: argument 'v' must have shape [B, T, H, V] = [{B}, {T}, {H}, V], got {_shape(v)}"
        )
    V = v.shape[3]
    expect_ndim(op, g_name, g, 4, "[B, T, H, K]")
    expect_shape(op, g_name, g, q.shape, "[B, T, H, K] (as q)")
    if H < 1 or K < 1 or V < 1:
        raise ValueError(f"{op}: H, K and V must be >= 1, got H={H}, K={K}, V={V}")
    expect_float_dtype(op, "q", q)
    for name, x in (("k", k), ("v", v)):
        if x.dtype != q.dtype:
            raise TypeError(f"{op}: argument '{name}' must have the dtype of q ({q.dtype}), got {x.dtype}")
    expect_float_dtype(op, g_name, g)
    for name, x in (("k", k), ("v", v), (g_name, g)):
        expect_same_device(op, name, x, q, "q")
    scale = resolve_scale(op, scale, K)
    cu = None
    N = B
    if cu_seqlens is not None:
        cu = check_cu_seqlens(op, cu_seqlens, B, T, q)
        N = cu.numel() - 1
    h0 = None
    if initial_state is not None:
        h0 = check_state(op, "initial_state", initial_state, (N, H, K, V), q).contiguous()
    if check_gates:
        check_gates_nonpositive(op, g_name, g)
    return q.contiguous(), k.contiguous(), v.contiguous(), g.contiguous(), scale, h0, cu
