"""Bad input gets a ValueError/TypeError that names the argument (kernels.md §5)."""
import re

import pytest
import torch

import horizonstream_kernels as hk

from .gla_inputs import make_inputs

OPS = [hk.chunk_gla, hk.fused_recurrent_gla]


def _inputs(B=2, T=10, H=2, K=8, V=6, dtype=torch.float32):
    q, k, v, g, _ = make_inputs(B, T, H, K, V, dtype=dtype)
    return q, k, v, g


@pytest.mark.parametrize("op", OPS)
@pytest.mark.parametrize(
    "mutate,exc,pattern",
    [
        (lambda a: (a[0][0],) + a[1:], ValueError, r"'q' must be 4-D \[B, T, H, K\], got shape \[10, 2, 8\]"),
        (lambda a: (a[0], a[1][:, :5]) + a[2:], ValueError, r"'k' must have shape .*\[2, 10, 2, 8\], got \[2, 5, 2, 8\]"),
        (lambda a: (a[0], a[1], a[2][:, :, :1], a[3]), ValueError, r"'v' must have shape \[B, T, H, V\] = \[2, 10, 2, V\], got \[2, 10, 1, 6\]"),
        (lambda a: (a[0], a[1], a[2], a[3][..., :4]), ValueError, r"'g' must have shape|'gk' must have shape"),
        (lambda a: (a[0], a[1].double()) + a[2:], TypeError, r"'k' must have the dtype of q"),
        (lambda a: (a[0].int(),) + a[1:], TypeError, r"'q' must have dtype in"),
        (lambda a: (a[0], a[1], a[2], a[3].long()), TypeError, r"must have dtype in"),
        (lambda a: (a[0].numpy(),) + a[1:], TypeError, r"'q' must be a torch.Tensor"),
        (lambda a: (a[0], a[1], a[2], a[3].to("meta")), ValueError, r"is on meta, expected cpu like 'q'"),
    ],
)
def test_malformed_tensors(op, mutate, exc, pattern):
    with pytest.raises(exc, match=pattern):
        op(*mutate(_inputs()))


@pytest.mark.parametrize("op", OPS)
def test_initial_state_checks(op):
    q, k, v, g = _inputs()
    with pytest.raises(ValueError, match=re.escape("'initial_state' must have shape [N, H, K, V] = [2, 2, 8, 6], got [2, 2, 6, 8]")):
        op(q, k, v, g, initial_state=torch.zeros(2, 2, 6, 8))
    with pytest.raises(ValueError, match=r"'initial_state' must be 4-D"):
        op(q, k, v, g, initial_state=torch.zeros(2, 8, 6))
    with pytest.raises(TypeError, match=r"'initial_state' must have dtype in \(float32\), got torch.bfloat16"):
        op(q, k, v, g, initial_state=torch.zeros(2, 2, 8, 6, dtype=torch.bfloat16))
    with pytest.raises(TypeError, match=r"'initial_state' must be a torch.Tensor"):
        op(q, k, v, g, initial_state=[0.0])


@pytest.mark.parametrize("op", OPS)
def test_cu_seqlens_checks(op):
    q, k, v, g = _inputs(B=1, T=10)
    bad = [
        (torch.tensor([0.0, 10.0]), TypeError, r"'cu_seqlens' must have dtype int64"),
        (torch.tensor([[0, 10]]), ValueError, r"'cu_seqlens' must be 1-D \[N \+ 1\]"),
        (torch.tensor([0]), ValueError, r"'cu_seqlens' must be 1-D \[N \+ 1\]"),
        (torch.tensor([1, 10]), ValueError, r"'cu_seqlens' must start at 0, got 1"),
        (torch.tensor([0, 9]), ValueError, r"'cu_seqlens' must end at T = 10, got 9"),
        (torch.tensor([0, 6, 4, 10]), ValueError, r"'cu_seqlens' must be non-decreasing"),
    ]
    for cu, exc, pattern in bad:
        with pytest.raises(exc, match=pattern):
            op(q, k, v, g, cu_seqlens=cu)
    q2, k2, v2, g2 = _inputs(B=2, T=10)
    with pytest.raises(ValueError, match=r"'cu_seqlens' requires B == 1 .*, got B = 2"):
        op(q2, k2, v2, g2, cu_seqlens=torch.tensor([0, 10]))
    with pytest.raises(ValueError, match=r"'initial_state' must have shape \[N, H, K, V\] = \[3, 2, 8, 6\]"):
        op(q, k, v, g, cu_seqlens=torch.tensor([0, 3, 5, 10]), initial_state=torch.zeros(1, 2, 8, 6))
    # int32 offsets are accepted
    op(q, k, v, g, cu_seqlens=torch.tensor([0, 3, 10], dtype=torch.int32))


@pytest.mark.parametrize("op", OPS)
def test_scale_backend_and_gate_checks(op):
    q, k, v, g = _inputs()
    with pytest.raises(TypeError, match=r"'scale' must be a float or None"):
        op(q, k, v, g, scale="0.1")
    with pytest.raises(ValueError, match=r"'scale' must be finite"):
        op(q, k, v, g, scale=float("nan"))
    with pytest.raises(ValueError, match=r"backend must be one of"):
        op(q, k, v, g, backend="triton")
    op(q, k, v, g, check_gates=True)  # logsigmoid gates are <= 0
    with pytest.raises(ValueError, match=r"must be <= 0 .* check_gates=True, got max 0.5"):
        bad_g = torch.where(torch.arange(g.numel()).view_as(g) == 3, torch.tensor(0.5), g)
        op(q, k, v, bad_g, check_gates=True)


def test_gla_step_checks():
    q, k, v, g = _inputs(T=3)
    state = torch.zeros(2, 2, 8, 6)
    with pytest.raises(ValueError, match=r"at most 64 tokens, got T = 65"):
        hk.gla_step(*_inputs(T=65), state)
    with pytest.raises(ValueError, match=r"'state' must have shape \[N, H, K, V\] = \[2, 2, 8, 6\], got \[1, 2, 8, 6\]"):
        hk.gla_step(q, k, v, g, torch.zeros(1, 2, 8, 6))
    with pytest.raises(TypeError, match=r"'state' must have dtype in \(float32\)"):
        hk.gla_step(q, k, v, g, state.half())
    with pytest.raises(TypeError, match=r"'state' must be torch.float64 for torch.float64 inputs"):
        hk.gla_step(*(x.double() for x in (q, k, v, g)), state)
    with pytest.raises(ValueError, match=r"'state' must be contiguous"):
        hk.gla_step(q, k, v, g, torch.zeros(2, 2, 6, 8).transpose(2, 3))
    with pytest.raises(TypeError, match=r"'state' must be a torch.Tensor"):
        hk.gla_step(q, k, v, g, None)
    with pytest.raises(RuntimeError, match=r"has no autograd"):
        hk.gla_step(q.requires_grad_(), k, v, g, state)


def test_cuda_tensors_without_cuda_kernels_raise_clearly():
    if hk.has_cuda_kernels() or not torch.cuda.is_available():
        pytest.skip("applies to a CPU-only build on a machine with a GPU")
    q, k, v, g = (x.cuda() for x in _inputs())
    with pytest.raises(RuntimeError, match=r"no CUDA kernels"):
        hk.chunk_gla(q, k, v, g)


def test_check_gates_rejects_nan_and_scale_accepts_numpy_scalars():
    import numpy as np

    q, k, v, g = _inputs()
    g_nan = g.clone()
    g_nan[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"must be <= 0 .* got max nan"):
        hk.chunk_gla(q, k, v, g_nan, check_gates=True)
    o32, _ = hk.chunk_gla(q, k, v, g, scale=np.float32(0.5))
    o, _ = hk.chunk_gla(q, k, v, g, scale=0.5)
    assert torch.equal(o, o32)


def test_check_gates_under_torch_compile():
    q, k, v, g = _inputs()
    f = torch.compile(lambda *a: hk.chunk_gla(*a, check_gates=True)[0], fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(f(q, k, v, g), hk.chunk_gla(q, k, v, g)[0])
    with pytest.raises(RuntimeError, match="must be <= 0"):
        f(q, k, v, g.abs() + 0.1)


def test_fla_keywords_run_unchanged_or_refuse_clearly():
    """fla's chunk_gla / fused_recurrent_gla keywords: accepted at their defaults (so fla calls
    run as written); state_v_first and reverse are tested in test_gla.py; gv, a value-side
    decay the kernels do not have, is refused with NotImplementedError."""
    q = torch.randn(1, 9, 2, 4)
    g = -torch.rand(1, 9, 2, 4)
    o, _ = hk.chunk_gla(q=q, k=q, v=q, g=g, state_v_first=False, cu_seqlens_cpu=None)
    o2, _ = hk.fused_recurrent_gla(q=q, k=q, v=q, gk=g, gv=None, reverse=False, state_v_first=False)
    torch.testing.assert_close(o, o2)
    with pytest.raises(NotImplementedError, match="gv"):  # a value-side decay: not in the kernels
        hk.fused_recurrent_gla(q, q, q, g, gv=g)
    with pytest.raises(TypeError, match="state_v_first"):
        hk.chunk_gla(q, q, q, g, state_v_first=1)
    with pytest.raises(TypeError, match="reverse"):
        hk.fused_recurrent_gla(q, q, q, g, reverse="yes")



def test_fused_recurrent_gla_without_gk_is_no_decay():
    """gk=None is no decay, as in fla."""
    q, k, v, _, _ = make_inputs(1, 12, 2, 4, 3, seed=5)
    torch.testing.assert_close(hk.fused_recurrent_gla(q, k, v)[0],
                               hk.fused_recurrent_gla(q, k, v, torch.zeros_like(q))[0], rtol=0, atol=0)
