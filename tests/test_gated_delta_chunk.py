"""The chunked CPU kernel of the gated delta rule (chunk_gated_delta →
torch.ops.horizonstream.chunk_gated_delta_fwd/bwd) against the naive recurrence.

The kernel picks one of several factorisations of the decayed pair products per chunk
(whole chunk around r = 0, whole chunk around the per-channel midpoint, 16-row blocks,
16-row blocks with a pairwise diagonal, fully pairwise rows for positive gates), so the
gate strengths below are chosen to reach each of them: per-token log-decay ≈ 0.8·strength,
i.e. strength 1e-4 / 0.05 → r = 0, 1.5 → midpoint, 3 → row blocks, 8 and 30 → pairwise
diagonal, `positive` → pairwise rows.
"""
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, strategies as st

import horizonstream_kernels as hk
from horizonstream_kernels.reference import naive_recurrent_gated_delta

from .conftest import require_kernel
from .gla_inputs import rel_err

STRENGTHS = [1e-4, 0.05, 1.5, 3.0, 8.0, 30.0]


def _gate(shape, strength, gen, mode="plain"):
    g = F.logsigmoid(torch.randn(shape, generator=gen, dtype=torch.float64)) * strength
    if mode == "resets":  # some tokens forget everything: very strong, −1000, and −inf gates
        u = torch.rand(shape[:-1], generator=gen, dtype=torch.float64).unsqueeze(-1).expand(shape)
        g = torch.where(u < 0.05, torch.full_like(g, -1000.0), g)
        g = torch.where((u > 0.05) & (u < 0.08), torch.full_like(g, float("-inf")), g)
        g = torch.where((u > 0.08) & (u < 0.12), torch.full_like(g, -60.0), g)
    elif mode == "positive":  # growth: b rises by up to ~4.5 per token (pairwise rows)
        g = torch.rand(shape, generator=gen, dtype=torch.float64) * 4.5
    return g


def _beta(shape, gen, mode):
    if mode == "zero":
        return torch.zeros(shape, dtype=torch.float64)
    if mode == "one":
        return torch.ones(shape, dtype=torch.float64)
    if mode == "binary":
        return (torch.rand(shape, generator=gen, dtype=torch.float64) > 0.5).double()
    return torch.rand(shape, generator=gen, dtype=torch.float64)


def _inputs(B, T, H, K, V, strength, seed, gate_mode="plain", beta_mode="uniform", n_states=None):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(s, generator=gen, dtype=torch.float64)  # noqa: E731
    q, k, v = r(B, T, H, K), r(B, T, H, K), r(B, T, H, V)
    k = k / k.norm(dim=-1, keepdim=True)  # keep the delta rule contractive without the in-op norm
    g = _gate((B, T, H, K), strength, gen, gate_mode)
    beta = _beta((B, T, H), gen, beta_mode)
    h0 = r(n_states or B, H, K, V)
    return q, k, v, g, beta, h0


def _run(fn, tensors, n_main, with_state, in_op_gate, l2, cu=None, scale=0.4):
    """fn's outputs and the gradients of a loss on o and the final state w.r.t. every tensor."""
    xs = [x.clone().requires_grad_() for x in tensors]
    rest = iter(xs[n_main:])
    h0 = next(rest) if with_state else None
    A_log, dt_bias = (next(rest), next(rest)) if in_op_gate else (None, None)
    o, ht = fn(*xs[:n_main], scale=scale, initial_state=h0, output_final_state=True,
               use_qk_l2norm_in_kernel=l2, A_log=A_log, dt_bias=dt_bias, cu_seqlens=cu)
    w = torch.linspace(-1, 1, o.numel(), dtype=o.dtype).view_as(o)
    loss = (o * w).sum() + o.square().sum() + (ht * ht.detach().sin()).sum()
    return o, ht, torch.autograd.grad(loss, xs)


def _compare(got, want, tol_out, tol_grad, names):
    """Relative errors; a gradient is measured against its own norm plus 1e-3 of the largest
    gradient, since some are exactly 0 in exact arithmetic (with K = 1 and β = 1 the state
    forgets g entirely) and then both sides hold nothing but their own rounding."""
    (o, ht, grads), (ro, rh, rgrads) = got, want
    assert rel_err(o, ro) < tol_out, ("o", rel_err(o, ro))
    assert rel_err(ht, rh) < tol_out, ("final_state", rel_err(ht, rh))
    scale = max(float(b.double().norm()) for b in rgrads)
    for name, a, b in zip(names, grads, rgrads):
        assert torch.isfinite(a).all(), name
        err = float((a.double() - b.double()).norm())
        assert err <= tol_grad * (float(b.double().norm()) + 1e-3 * scale), (name, err, float(b.norm()))


@given(T=st.sampled_from([1, 15, 17, 63, 64, 65, 130, 200]), K=st.integers(1, 20),
       V=st.integers(1, 20), strength=st.sampled_from(STRENGTHS),
       gate_mode=st.sampled_from(["plain", "plain", "resets"]),
       beta_mode=st.sampled_from(["uniform", "uniform", "zero", "one", "binary"]),
       l2=st.booleans(), in_op_gate=st.booleans(), with_state=st.booleans(),
       seed=st.integers(0, 2**16))
def test_chunk_kernel_matches_recurrence_fp64(T, K, V, strength, gate_mode, beta_mode, l2,
                                              in_op_gate, with_state, seed):
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(2, T, 2, K, V, strength, seed, gate_mode, beta_mode)
    if in_op_gate:  # raw gate input: keep it finite (the in-op gate is ≤ 0 by construction)
        g = torch.randn(g.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed + 7)
    # A_log spreads the in-op decay over weak to strong heads (exp(A_log) from 0.05 to 20)
    A_log = (torch.rand(2, generator=gen, dtype=torch.float64) * 6 - 3) if in_op_gate else None
    dt_bias = torch.randn(2 * K, generator=gen, dtype=torch.float64) if in_op_gate else None
    tensors = [q, k, v, g, beta] + ([h0] if with_state else []) + ([A_log, dt_bias] if in_op_gate else [])
    names = ["q", "k", "v", "g", "beta"] + (["h0"] if with_state else []) + (["A_log", "dt_bias"] if in_op_gate else [])
    got = _run(hk.chunk_gated_delta, tensors, 5, with_state, in_op_gate, l2)
    want = _run(naive_recurrent_gated_delta, tensors, 5, with_state, in_op_gate, l2)
    _compare(got, want, 1e-10, 1e-9, names)


@pytest.mark.parametrize("strength", STRENGTHS)
@pytest.mark.parametrize("gate_mode", ["plain", "resets"])
def test_chunk_kernel_fp32_is_tight(strength, gate_mode):
    """fp32 inputs against the fp64 recurrence on the same (fp32-rounded) values: the
    chunk form loses no more than a few ulp per step, like the token recurrence."""
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(1, 150, 2, 32, 24, strength, 11, gate_mode)
    xs32 = [x.float() for x in (q, k, v, g, beta, h0)]
    got = _run(hk.chunk_gated_delta, xs32, 5, True, False, False)
    want = _run(naive_recurrent_gated_delta, [x.double() for x in xs32], 5, True, False, False)
    _compare(got, want, 2e-6, 2e-5, ["q", "k", "v", "g", "beta", "h0"])
    # and no worse than the token-recurrence kernel on the same inputs, within a small factor
    rec = _run(hk.fused_recurrent_gated_delta, xs32, 5, True, False, False)
    assert rel_err(got[0], want[0]) < 20 * rel_err(rec[0], want[0]) + 1e-7


def test_positive_gates_and_weak_after_strong():
    """Growing gates (b rises, the pairwise-row path) and a weak span after g = −1000 (where an
    fp32 cumulative gate would lose the small differences)."""
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(1, 40, 2, 6, 5, 1.0, 5, "positive")
    got = _run(hk.chunk_gated_delta, [q, k, v, g, beta, h0], 5, True, False, False)
    want = _run(naive_recurrent_gated_delta, [q, k, v, g, beta, h0], 5, True, False, False)
    _compare(got, want, 1e-10, 1e-9, ["q", "k", "v", "g", "beta", "h0"])
    q, k, v, g, beta, h0 = _inputs(1, 130, 2, 8, 6, 0.01, 6)
    g[:, 10] = -1000.0
    g[:, 70] = -1000.0
    xs32 = [x.float() for x in (q, k, v, g, beta, h0)]
    got = _run(hk.chunk_gated_delta, xs32, 5, True, False, False)
    want = _run(naive_recurrent_gated_delta, [x.double() for x in xs32], 5, True, False, False)
    _compare(got, want, 2e-6, 2e-5, ["q", "k", "v", "g", "beta", "h0"])


def test_blas_fallback_gives_the_same_result():
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(1, 100, 2, 8, 8, 3.0, 8)
    want = _run(hk.chunk_gated_delta, [q, k, v, g, beta, h0], 5, True, False, True)
    previous = torch.ops.horizonstream._set_cpu_blas(False)
    try:
        got = _run(hk.chunk_gated_delta, [q, k, v, g, beta, h0], 5, True, False, True)
    finally:
        torch.ops.horizonstream._set_cpu_blas(previous)
    _compare(got, want, 1e-12, 1e-12, ["q", "k", "v", "g", "beta", "h0"])


@given(lengths=st.lists(st.integers(0, 140), min_size=1, max_size=4).filter(lambda l: sum(l) > 0),
       strength=st.sampled_from([0.05, 3.0, 8.0]), seed=st.integers(0, 2**16))
def test_varlen_forward_and_gradients(lengths, strength, seed):
    require_kernel("cpu")
    T, N = sum(lengths), len(lengths)
    q, k, v, g, beta, h0 = _inputs(1, T, 2, 5, 4, strength, seed, n_states=N)
    cu = torch.tensor([0] + torch.tensor(lengths).cumsum(0).tolist())
    tensors = [q, k, v, g, beta, h0]
    got = _run(hk.chunk_gated_delta, tensors, 5, True, False, False, cu=cu)
    want = _run(naive_recurrent_gated_delta, tensors, 5, True, False, False, cu=cu)
    _compare(got, want, 1e-10, 1e-9, ["q", "k", "v", "g", "beta", "h0"])


@given(split=st.integers(1, 199), strength=st.sampled_from([0.05, 3.0]), seed=st.integers(0, 2**10))
def test_continuity_across_calls(split, strength, seed):
    """Two calls chained through the state equal one call, outputs and gradients."""
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(1, 200, 2, 6, 5, strength, seed)
    xs = [x.clone().requires_grad_() for x in (q, k, v, g, beta, h0)]
    o, ht = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True)
    full = torch.autograd.grad(o.square().sum() + ht.sum(), xs)
    ys = [x.clone().requires_grad_() for x in (q, k, v, g, beta, h0)]
    a, ha = hk.chunk_gated_delta(*(y[:, :split] for y in ys[:5]), initial_state=ys[5], output_final_state=True)
    b, hb = hk.chunk_gated_delta(*(y[:, split:] for y in ys[:5]), initial_state=ha, output_final_state=True)
    parts = torch.autograd.grad(a.square().sum() + b.square().sum() + hb.sum(), ys)
    assert rel_err(torch.cat([a, b], 1), o) < 1e-12 and rel_err(hb, ht) < 1e-12
    for x, y in zip(parts, full):
        assert rel_err(x, y) < 1e-11


@pytest.mark.parametrize("strength", [0.05, 1.5, 8.0])
def test_gradcheck(strength):
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(1, 70, 1, 3, 2, strength, 2)
    xs = [x.clone().requires_grad_() for x in (q, k, v, g, beta, h0)]

    def f(q, k, v, g, b, h):
        return hk.chunk_gated_delta(q, k, v, g, b, initial_state=h, output_final_state=True)

    assert torch.autograd.gradcheck(f, xs)


def test_opcheck():
    require_kernel("cpu")
    q, k, v, g, beta, h0 = (x.float() for x in _inputs(2, 70, 2, 8, 6, 1.0, 3))
    op = torch.ops.horizonstream.chunk_gated_delta_fwd
    torch.library.opcheck(op, (q, k, v, g, beta, 0.3, h0, None))
    torch.library.opcheck(op, tuple(x.clone().requires_grad_() if i in (0, 1, 2, 3, 4, 6) else x
                                    for i, x in enumerate((q, k, v, g, beta, 0.3, h0, None))))
    cu = torch.tensor([0, 30, 30, 70])
    qv, kv, vv, gv, bv = (x[:1] for x in (q, k, v, g, beta))
    torch.library.opcheck(op, (qv, kv, vv, gv, bv, 0.3, None, cu))
    torch.library.opcheck(torch.ops.horizonstream.chunk_gated_delta_bwd,
                          (q, k, v, g, beta, torch.randn_like(v), h0.clone(), 0.3, h0, None))


def test_nan_propagates_and_direct_calls_are_checked():
    require_kernel("cpu")
    q, k, v, g, beta, h0 = (x.float() for x in _inputs(1, 80, 2, 4, 3, 1.0, 4))
    g_nan = g.clone()
    g_nan[0, 70, 1, 2] = float("nan")
    o, ht = hk.chunk_gated_delta(q, k, v, g_nan, beta, initial_state=h0, output_final_state=True)
    # the NaN reaches its token and what follows (within its 64-token chunk the triangular
    # GEMMs may spread it to earlier rows too), never another head or an earlier chunk
    assert torch.isnan(o[0, 70:, 1]).all() and torch.isnan(ht[0, 1]).any()
    assert torch.isfinite(o[0, :, 0]).all() and torch.isfinite(o[0, :64]).all()
    assert torch.isfinite(ht[0, 0]).all()
    with pytest.raises(RuntimeError, match="beta must be"):
        torch.ops.horizonstream.chunk_gated_delta_fwd(q, k, v, g, beta[:, :5], 1.0, None, None)
    with pytest.raises(RuntimeError, match="cu_seqlens"):
        torch.ops.horizonstream.chunk_gated_delta_fwd(q, k, v, g, beta, 1.0, None, torch.tensor([0, 50, 40]))


def test_chunk_and_recurrent_kernels_agree_in_bf16():
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(2, 100, 2, 16, 16, 1.0, 9)
    xs = [x.bfloat16() for x in (q, k, v, g, beta)]
    o, ht = hk.chunk_gated_delta(*xs, initial_state=h0.float(), output_final_state=True)
    ro, rh = hk.fused_recurrent_gated_delta(*xs, initial_state=h0.float(), output_final_state=True)
    assert o.dtype == torch.bfloat16 and ht.dtype == torch.float32
    assert rel_err(o, ro) < 1e-2 and rel_err(ht, rh) < 1e-4


@pytest.mark.parametrize("strength", [0.0625, 1.5, 5.0])
def test_production_head_size_against_recurrence(strength):
    """K = V = 64 (the release's heads), several chunks, fp32 and fp64."""
    require_kernel("cpu")
    q, k, v, g, beta, h0 = _inputs(1, 300, 2, 64, 64, strength, 12)
    tensors = [q, k, v, g, beta, h0]
    names = ["q", "k", "v", "g", "beta", "h0"]
    got = _run(hk.chunk_gated_delta, tensors, 5, True, False, True)
    want = _run(naive_recurrent_gated_delta, tensors, 5, True, False, True)
    _compare(got, want, 1e-10, 1e-9, names)
    xs32 = [x.float() for x in tensors]
    got = _run(hk.chunk_gated_delta, xs32, 5, True, False, True)
    want = _run(naive_recurrent_gated_delta, [x.double() for x in xs32], 5, True, False, True)
    _compare(got, want, 5e-6, 5e-5, names)
