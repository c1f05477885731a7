"""chunk_gla / fused_recurrent_gla / gla_step against the naive recurrence (kernels.md §1, §7)."""
import pytest
import torch
from hypothesis import given, strategies as st

import horizonstream_kernels as hk
from horizonstream_kernels.reference import chunk_gla_reference, naive_recurrent_gla

from .conftest import DEVICES, exact_dtype_and_tol, poison_cuda_cache, require_kernel
from .gla_inputs import make_inputs, rel_err

# fp64 kernels are exact to rounding; fp32 accumulates ~1e-6; half precision inputs are
# rounded once on the way in and the output once on the way out.
TOLERANCE = {torch.float64: 1e-10, torch.float32: 2e-5, torch.bfloat16: 2e-2, torch.float16: 5e-3}

STRENGTHS = st.sampled_from([1e-4, 0.05, 1.0, 8.0, 60.0])
OPS = {"chunk": hk.chunk_gla, "recurrent": hk.fused_recurrent_gla}


def grad_err(name, got, want, q, k, want_all):
    """Relative error of a gradient. dg is the reverse cumulative sum of q⊙dq − k⊙dk (plus
    the final-state term), so it is measured against the size of those terms: an exact
    zero (the first token's gate without an initial state) comes out as their rounding."""
    if name != "g":
        return rel_err(got, want)
    dq, dk = want_all[0].double(), want_all[1].double()
    scale = (q.double() * dq).norm() + (k.double() * dk).norm() + want.double().norm()
    return float((got.double() - want.double()).norm().detach() / scale.detach().clamp_min(1e-30))


def _fp64_reference(q, k, v, g, h0=None, cu=None):
    return naive_recurrent_gla(
        q.double(), k.double(), v.double(), g.double(),
        initial_state=None if h0 is None else h0.double(), output_final_state=True, cu_seqlens=cu,
    )


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("op", sorted(OPS))
@given(
    B=st.integers(1, 2), T=st.sampled_from([1, 2, 17, 63, 64, 65, 130, 200]),
    H=st.integers(1, 3), K=st.integers(1, 40), V=st.integers(1, 40),
    strength=STRENGTHS, with_state=st.booleans(),
    use_scale=st.booleans(), seed=st.integers(0, 2**16),
)
def test_forward_matches_naive(device, op, B, T, H, K, V, strength, with_state, use_scale, seed):
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    q, k, v, g, h0 = make_inputs(B, T, H, K, V, strength=strength, dtype=dtype, device=device,
                                 seed=seed, with_state=with_state)
    scale = 0.37 if use_scale else None
    poison_cuda_cache(device)
    o, ht = OPS[op](q, k, v, g, scale=scale, initial_state=h0, output_final_state=True)
    ro, rh = naive_recurrent_gla(*(x.double() for x in (q, k, v, g)), scale=scale,
                                 initial_state=None if h0 is None else h0.double(),
                                 output_final_state=True)
    assert o.dtype == v.dtype and o.shape == (B, T, H, V)
    assert ht.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    assert ht.shape == (B, H, K, V)
    assert rel_err(o, ro) < tol
    assert rel_err(ht, rh) < tol


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("op", sorted(OPS))
@given(T=st.sampled_from([1, 40, 64, 100, 190]), K=st.sampled_from([8, 32, 64]),
       V=st.sampled_from([16, 48, 64]), strength=STRENGTHS, seed=st.integers(0, 2**16))
def test_forward_low_precision(device, dtype, op, T, K, V, strength, seed):
    require_kernel(device)
    q, k, v, g, h0 = make_inputs(2, T, 2, K, V, strength=strength, dtype=dtype, device=device,
                                 seed=seed, with_state=True)
    poison_cuda_cache(device)
    o, ht = OPS[op](q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = _fp64_reference(q, k, v, g, h0)
    assert o.dtype == dtype and ht.dtype == torch.float32
    assert rel_err(o, ro) < TOLERANCE[dtype]
    assert rel_err(ht, rh) < max(TOLERANCE[dtype], 1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_gate_dtype_is_independent_of_q(device):
    require_kernel(device)
    q, k, v, g, _ = make_inputs(1, 70, 2, 16, 16, dtype=torch.bfloat16, device=device)
    o32, _ = hk.chunk_gla(q, k, v, g.float())
    ro, _ = _fp64_reference(q, k, v, g.float(), None)
    assert rel_err(o32, ro) < TOLERANCE[torch.bfloat16]


@pytest.mark.parametrize("device", DEVICES)
@given(strength=st.sampled_from([0.05, 1.0]), positive=st.sampled_from([0.01, 0.3]),
       seed=st.integers(0, 2**16))
def test_positive_gates_are_computed_not_assumed_away(device, strength, positive, seed):
    # g > 0 grows the state, but the kernels must still compute the recurrence exactly.
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    q, k, v, g, _ = make_inputs(1, 150, 2, 12, 10, strength=strength, dtype=dtype, device=device,
                                seed=seed, positive=positive)
    o, ht = hk.chunk_gla(q, k, v, g, output_final_state=True)
    ro, rh = _fp64_reference(q, k, v, g)
    assert rel_err(o, ro) < tol and rel_err(ht, rh) < tol


def test_strong_decay_takes_exact_paths():
    # 100 nats per token: neither a whole chunk nor a 16-row block can be factorised, so
    # the exact pairwise path runs; the result must still be the recurrence.
    q, k, v, g, h0 = make_inputs(1, 128, 2, 8, 8, strength=0.0, with_state=True)
    g = torch.full_like(g, -100.0)
    g[:, ::7] = -0.01  # a mix of blocks that do and do not factorise
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = naive_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    assert rel_err(o, ro) < 1e-12 and rel_err(ht, rh) < 1e-12
    assert torch.isfinite(o).all()


@pytest.mark.parametrize("device", DEVICES)
@given(T1=st.integers(1, 130), T2=st.integers(1, 130), strength=STRENGTHS, seed=st.integers(0, 2**16))
def test_state_continuity(device, T1, T2, strength, seed):
    """Two calls chained through the final state equal one call over the concatenation."""
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    q, k, v, g, h0 = make_inputs(2, T1 + T2, 2, 24, 20, strength=strength, dtype=dtype,
                                 device=device, seed=seed, with_state=True)
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    a = [x[:, :T1] for x in (q, k, v, g)]
    b = [x[:, T1:] for x in (q, k, v, g)]
    o1, h1 = hk.chunk_gla(*a, initial_state=h0, output_final_state=True)
    o2, h2 = hk.fused_recurrent_gla(*b, initial_state=h1, output_final_state=True)
    assert rel_err(torch.cat([o1, o2], dim=1), o) < tol
    assert rel_err(h2, ht) < tol


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("op", sorted(OPS))
@given(lengths=st.lists(st.integers(0, 150), min_size=1, max_size=4).filter(lambda l: sum(l) > 0),
       strength=STRENGTHS, with_state=st.booleans(), seed=st.integers(0, 2**16))
def test_varlen_equals_separate_calls(device, op, lengths, strength, with_state, seed):
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    T = sum(lengths)
    N = len(lengths)
    q, k, v, g, h0 = make_inputs(1, T, 2, 16, 12, strength=strength, dtype=dtype, device=device,
                                 seed=seed, with_state=with_state, n_states=N)
    cu = torch.tensor([0] + list(torch.tensor(lengths).cumsum(0)), dtype=torch.int64, device=device)
    o, ht = OPS[op](q, k, v, g, initial_state=h0, output_final_state=True, cu_seqlens=cu)
    assert ht.shape == (N, 2, 16, 12)
    for n in range(N):
        s, e = int(cu[n]), int(cu[n + 1])
        h0_n = None if h0 is None else h0[n : n + 1]
        on, hn = _fp64_reference(*(x[:, s:e] for x in (q, k, v, g)), h0_n)
        if e > s:
            assert rel_err(o[:, s:e], on) < tol
        expected_state = hn if e > s else (h0_n.double() if h0_n is not None else torch.zeros_like(hn))
        # atol relative to the state's scale: an element that cancels to ~0 carries the
        # rounding of its larger terms (fp32 on CUDA: 60 tokens of |k v| ~ 20 gave 1e-5)
        atol = tol * max(float(expected_state.abs().max()), 1e-2)
        assert torch.allclose(ht[n : n + 1].double(), expected_state, rtol=tol, atol=atol)


@pytest.mark.parametrize("device", DEVICES)
@given(T=st.sampled_from([1, 5, 63, 64, 130]), strength=STRENGTHS, with_state=st.booleans(),
       varlen=st.booleans(), seed=st.integers(0, 2**16))
def test_backward_matches_autograd_of_naive(device, T, strength, with_state, varlen, seed):
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    q, k, v, g, h0 = make_inputs(1 if varlen else 2, T, 2, 12, 10, strength=strength,
                                 dtype=dtype, device=device, seed=seed, with_state=with_state,
                                 n_states=2 if varlen else None)
    cu = torch.tensor([0, T // 3, T], device=device) if varlen else None
    tensors = [q, k, v, g] + ([h0] if with_state else [])
    leaves = [x.clone().requires_grad_() for x in tensors]
    leaves64 = [x.detach().double().requires_grad_() for x in tensors]
    gen = torch.Generator().manual_seed(seed + 1)
    do = torch.randn(v.shape, generator=gen, dtype=torch.float64).to(device)
    N = 2
    dht = torch.randn((N, 2, 12, 10), generator=gen, dtype=torch.float64).to(device)
    grads = []
    for fn, xs in ((hk.chunk_gla, leaves), (naive_recurrent_gla, leaves64)):
        h0_arg = xs[4] if with_state else None
        o, ht = fn(*xs[:4], initial_state=h0_arg, output_final_state=True, cu_seqlens=cu)
        loss = (o.double() * do).sum() + (ht.double() * dht).sum()
        grads.append(torch.autograd.grad(loss, xs))
    for name, got, want in zip("q k v g h0".split(), *grads):
        assert grad_err(name, got, want, leaves64[0], leaves64[1], grads[1]) < 10 * tol, name


@pytest.mark.parametrize("device", DEVICES)
def test_backward_without_final_state_and_recurrent_op(device):
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    q, k, v, g, _ = make_inputs(2, 90, 2, 8, 8, strength=1.0, dtype=dtype, device=device)
    leaves64 = [x.double().requires_grad_() for x in (q, k, v, g)]
    want = torch.autograd.grad(naive_recurrent_gla(*leaves64)[0].square().sum(), leaves64)
    for fn in (hk.chunk_gla, hk.fused_recurrent_gla):
        leaves = [x.clone().requires_grad_() for x in (q, k, v, g)]
        got = torch.autograd.grad(fn(*leaves)[0].double().square().sum(), leaves)
        for name, a, b in zip("q k v g".split(), got, want):
            assert grad_err(name, a, b, leaves64[0], leaves64[1], want) < 10 * tol, name


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_backward_low_precision(device, dtype):
    require_kernel(device)
    q, k, v, g, h0 = make_inputs(2, 150, 2, 32, 32, strength=0.5, dtype=dtype, device=device,
                                 with_state=True)
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g, h0)]
    leaves = [x.detach().requires_grad_() for x in (q, k, v, g, h0)]
    do = torch.randn(v.shape, dtype=torch.float64, device=device)
    o, _ = hk.chunk_gla(*leaves[:4], initial_state=leaves[4])
    got = torch.autograd.grad((o.double() * do).sum(), leaves)
    ro, _ = naive_recurrent_gla(*leaves64[:4], initial_state=leaves64[4])
    want = torch.autograd.grad((ro * do).sum(), leaves64)
    for name, a, b, leaf in zip("q k v g h0".split(), got, want, leaves):
        assert a.dtype == leaf.dtype
        assert grad_err(name, a, b, leaves64[0], leaves64[1], want) < 5 * TOLERANCE[dtype], name


@pytest.mark.parametrize("device", DEVICES)
@given(B=st.integers(1, 3), T=st.sampled_from([1, 2, 16, 64]), strength=STRENGTHS,
       seed=st.integers(0, 2**16), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_gla_step_updates_state_in_place(device, B, T, strength, seed, dtype):
    require_kernel(device)
    if device == "cuda" and dtype == torch.float64:
        dtype = torch.float32  # the CUDA kernels take fp32/bf16/fp16
    q, k, v, g, h0 = make_inputs(B, T, 2, 20, 12, strength=strength, dtype=dtype, device=device,
                                 seed=seed, with_state=True)
    state = h0.clone()
    ptr = state.data_ptr()
    o = hk.gla_step(q, k, v, g, state)
    ro, rh = _fp64_reference(q, k, v, g, h0)
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    assert state.data_ptr() == ptr
    assert rel_err(o, ro) < tol and rel_err(state, rh) < tol


def test_streaming_steps_equal_one_chunked_call():
    q, k, v, g, h0 = make_inputs(2, 200, 2, 16, 16, strength=0.3, dtype=torch.float32, with_state=True)
    state = h0.clone()
    outs = [hk.gla_step(*(x[:, t : t + 7] for x in (q, k, v, g)), state) for t in range(0, 200, 7)]
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    assert rel_err(torch.cat(outs, dim=1), o) < 2e-5 and rel_err(state, ht) < 2e-5


def test_inputs_are_not_written():
    q, k, v, g, h0 = make_inputs(1, 100, 2, 8, 8, dtype=torch.float32, with_state=True)
    before = [x.clone() for x in (q, k, v, g, h0)]
    for fn in (hk.chunk_gla, hk.fused_recurrent_gla):
        fn(q, k, v, g, initial_state=h0, output_final_state=True)
    for a, b in zip(before, (q, k, v, g, h0)):
        assert torch.equal(a, b)


def test_non_contiguous_inputs():
    q, k, v, g, h0 = make_inputs(2, 80, 3, 16, 16, dtype=torch.float32, with_state=True)
    # [B, H, T, D] storage viewed as [B, T, H, D]: strided, not contiguous
    qt, kt, vt, gt = (x.transpose(1, 2).contiguous().transpose(1, 2) for x in (q, k, v, g))
    assert not qt.is_contiguous()
    h0t = h0.transpose(2, 3).contiguous().transpose(2, 3)
    o, ht = hk.chunk_gla(qt, kt, vt, gt, initial_state=h0t, output_final_state=True)
    ro, rh = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    assert torch.equal(o, ro) and torch.equal(ht, rh)


def test_output_final_state_false_returns_none():
    q, k, v, g, _ = make_inputs(1, 10, 1, 4, 4, dtype=torch.float32)
    for fn in (hk.chunk_gla, hk.fused_recurrent_gla):
        assert fn(q, k, v, g)[1] is None


def test_blas_fallback_gives_the_same_result():
    q, k, v, g, h0 = make_inputs(2, 150, 2, 20, 12, strength=1.0, with_state=True)
    with_blas = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    previous = torch.ops.horizonstream._set_cpu_blas(False)
    try:
        without = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    finally:
        torch.ops.horizonstream._set_cpu_blas(previous)
    for a, b in zip(with_blas, without):
        assert rel_err(a, b) < 1e-12


def test_empty_sequence():
    q, k, v, g, h0 = make_inputs(2, 0, 2, 4, 4, dtype=torch.float32, with_state=True)
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    assert o.shape == (2, 0, 2, 4) and torch.equal(ht, h0)


@pytest.mark.parametrize("device", DEVICES)
@given(T=st.sampled_from([1, 33, 64, 100]), strength=STRENGTHS, varlen=st.booleans(),
       seed=st.integers(0, 2**16))
def test_reference_chunked_form_matches_naive(device, T, strength, varlen, seed):
    q, k, v, g, h0 = make_inputs(1, T, 2, 10, 6, strength=strength, device=device, seed=seed,
                                 with_state=True, n_states=2 if varlen else 1)
    cu = torch.tensor([0, T // 2, T], device=device) if varlen else None
    o, ht = chunk_gla_reference(q, k, v, g, initial_state=h0, output_final_state=True,
                                cu_seqlens=cu, chunk_size=16)
    ro, rh = naive_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True, cu_seqlens=cu)
    assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10


@pytest.mark.parametrize("device", DEVICES)
def test_reference_backend_on_every_op(device):
    q, k, v, g, h0 = make_inputs(1, 40, 2, 8, 8, device=device, with_state=True)
    for fn in (hk.chunk_gla, hk.fused_recurrent_gla):
        o, ht = fn(q, k, v, g, initial_state=h0, output_final_state=True, backend="reference")
        ro, rh = naive_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True)
        assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10
    state = h0.clone()
    o = hk.gla_step(q, k, v, g, state, backend="reference")
    assert rel_err(o, ro) < 1e-10 and rel_err(state, rh) < 1e-10


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
def test_hard_reset_gate_minus_inf(dtype):
    # g = -inf zeroes the state (γ = 0); the chunked kernel must not form -inf - (-inf).
    q, k, v, g, h0 = make_inputs(1, 150, 2, 6, 5, strength=0.3, dtype=dtype, with_state=True)
    g[0, 3, 0, :] = float("-inf")
    g[0, 70, 1, 2] = float("-inf")
    for fn in OPS.values():
        o, ht = fn(q, k, v, g, initial_state=h0, output_final_state=True)
        ro, rh = naive_recurrent_gla(q.double(), k.double(), v.double(), g.double(),
                                     initial_state=h0.double(), output_final_state=True)
        assert torch.isfinite(o).all() and torch.isfinite(ht).all()
        assert rel_err(o, ro) < TOLERANCE[dtype] and rel_err(ht, rh) < TOLERANCE[dtype]


@pytest.mark.parametrize("strong", [-10.0, -100.0, -1000.0])
def test_fp32_weak_span_after_strong_decay_keeps_precision(strong):
    # exp(b_i - b_j) of a weak span after a strong one is a difference of two large
    # cumulative sums; the kernel sums in fp64 so fp32 inputs stay at fp32 accuracy.
    q, k, v, g, _ = make_inputs(1, 64, 1, 4, 4, dtype=torch.float32)
    g = torch.full_like(g, -0.01)
    g[:, :32] = strong
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g)]
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g)]
    o, ht = hk.chunk_gla(*leaves, output_final_state=True)
    ro, rh = naive_recurrent_gla(*leaves64, output_final_state=True)
    assert rel_err(o, ro) < 2e-5 and rel_err(ht, rh) < 2e-5
    got = torch.autograd.grad(o.double().sum() + ht.double().sum(), leaves)
    want = torch.autograd.grad(ro.sum() + rh.sum(), leaves64)
    for name, a, b in zip("q k v g".split(), got, want):
        assert grad_err(name, a, b, leaves64[0], leaves64[1], want) < 2e-5, name


def test_direct_op_call_checks_cu_seqlens_values():
    # Python validates in eager mode; the kernel itself must still refuse bad offsets
    # (direct torch.ops callers, traced graphs) instead of reading out of bounds.
    q, k, v, g, _ = make_inputs(1, 10, 2, 4, 3, dtype=torch.float32)
    for cu in ([0, 4, 10_000_000], [0, 4, 40], [0, 6, 4, 10], [2, 10]):
        with pytest.raises(RuntimeError, match="cu_seqlens"):
            torch.ops.horizonstream.chunk_gla_fwd(q, k, v, g, 0.5, None, torch.tensor(cu))


def _reverse_recurrence(q, k, v, g, scale, h0, bounds, packed):
    """fla's reverse=True written out in fp64: each sequence from its last token to its first,
    S ← diag(exp(g_t)) S + k_t v_tᵀ, o_t = scale · q_tᵀ S. Returns o and the states after
    each sequence's first token."""
    q, k, v, g = (x.double() for x in (q, k, v, g))
    B, T, H, K = q.shape
    o = torch.zeros(B, T, H, v.shape[-1], dtype=torch.float64)
    states = []
    for n, (s, e) in enumerate(bounds):
        b = 0 if packed else n  # packed along T (cu_seqlens, B == 1) or one sequence per batch row
        S = torch.zeros(H, K, v.shape[-1], dtype=torch.float64) if h0 is None else h0[n].double().clone()
        for t in reversed(range(s, e)):
            S = torch.exp(g[b, t])[:, :, None] * S + k[b, t][:, :, None] * v[b, t][:, None, :]
            o[b, t] = scale * torch.einsum("hk,hkv->hv", q[b, t], S)
        states.append(S)
    return o, torch.stack(states)


@pytest.mark.parametrize("device", DEVICES)
@given(lengths=st.lists(st.integers(0, 90), min_size=1, max_size=3).filter(lambda l: sum(l) > 0),
       packed=st.booleans(), strength=STRENGTHS, with_state=st.booleans(), seed=st.integers(0, 2**16))
def test_fused_recurrent_reverse_matches_the_reverse_recurrence(device, lengths, packed, strength, with_state,
                                                                seed):
    """fla's reverse=True, with packed sequences (cu_seqlens) or a batch of equal ones."""
    require_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    if not packed:
        lengths = [max(lengths)] * len(lengths)
    B, T = (1, sum(lengths)) if packed else (len(lengths), lengths[0])
    q, k, v, g, h0 = make_inputs(B, T, 2, 8, 6, strength=strength, dtype=dtype, device=device, seed=seed,
                                 with_state=with_state, n_states=len(lengths))
    cu = torch.tensor([0] + torch.tensor(lengths).cumsum(0).tolist(), dtype=torch.int64, device=device)
    bounds = [(int(cu[n]), int(cu[n + 1])) for n in range(len(lengths))] if packed else [(0, T)] * B
    o, ht = hk.fused_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True,
                                   cu_seqlens=cu if packed else None, reverse=True)
    want_o, want_h = _reverse_recurrence(q.cpu(), k.cpu(), v.cpu(), g.cpu(), 8 ** -0.5,
                                         None if h0 is None else h0.cpu(), bounds, packed)
    assert rel_err(o.cpu(), want_o) < tol
    assert rel_err(ht.cpu(), want_h) < tol


def test_fused_recurrent_reverse_gradcheck():
    q, k, v, g, h0 = make_inputs(1, 9, 2, 4, 3, strength=1.0, seed=3, with_state=True, n_states=2)
    cu = torch.tensor([0, 4, 9])
    leaves = [x.requires_grad_() for x in (q, k, v, g, h0)]

    def f(q, k, v, g, h0):
        o, ht = hk.fused_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True, cu_seqlens=cu,
                                       reverse=True)
        return o, ht

    assert torch.autograd.gradcheck(f, leaves)


@pytest.mark.parametrize("op", sorted(OPS))
def test_state_v_first_is_the_transposed_state(op):
    """fla's state_v_first=True: initial_state and final_state as [N, H, V, K]."""
    q, k, v, g, h0 = make_inputs(2, 70, 2, 8, 6, seed=4, with_state=True)
    o, ht = OPS[op](q, k, v, g, initial_state=h0, output_final_state=True)
    o_vk, ht_vk = OPS[op](q, k, v, g, initial_state=h0.transpose(-1, -2).contiguous(), output_final_state=True,
                          state_v_first=True)
    assert ht_vk.shape == (2, 2, 6, 8) and ht_vk.is_contiguous()
    torch.testing.assert_close(o_vk, o, rtol=0, atol=0)
    torch.testing.assert_close(ht_vk, ht.transpose(-1, -2), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"\[N, H, K, V\]"):  # an untransposed state has the wrong shape
        OPS[op](q, k, v, g, initial_state=h0, state_v_first=True)
