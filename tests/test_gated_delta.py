"""chunk_gated_delta & co. against the naive gated delta recurrence (kernels.md §2)."""
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, strategies as st

import horizonstream_kernels as hk
from horizonstream_kernels.reference import naive_recurrent_gated_delta

from .conftest import DEVICES
from .gla_inputs import rel_err


def require_delta_kernel(device):
    # These cases compare fp64 runs at 1e-10; the CUDA kernels take fp32/bf16/fp16 only, so
    # their CUDA counterparts (dtype tolerances) live in test_gated_delta_cuda.py.
    if device == "cuda":
        pytest.skip("fp64 cases: the CUDA kernels are tested in test_gated_delta_cuda.py")


def _inputs(B, T, H, K, V, strength, seed, dtype=torch.float64, device="cpu", n_states=None):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(s, generator=gen, dtype=torch.float64)  # noqa: E731
    q, k, v = r(B, T, H, K), r(B, T, H, K), r(B, T, H, V)
    k = k / k.norm(dim=-1, keepdim=True)
    g = F.logsigmoid(r(B, T, H, K)) * strength
    beta = torch.rand(B, T, H, generator=gen, dtype=torch.float64)
    h0 = r(n_states or B, H, K, V)
    cast = lambda x: x.to(dtype=dtype, device=device)  # noqa: E731
    return [cast(x) for x in (q, k, v, g, beta)] + [h0.to(device=device, dtype=torch.float64 if dtype == torch.float64 else torch.float32)]


OPS = {"chunk": hk.chunk_gated_delta, "recurrent": hk.fused_recurrent_gated_delta}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("op", sorted(OPS))
@given(T=st.sampled_from([1, 17, 64, 65, 130]), K=st.integers(1, 20), V=st.integers(1, 20),
       strength=st.sampled_from([1e-4, 0.5, 5.0]), l2=st.booleans(), in_op_gate=st.booleans(),
       with_state=st.booleans(), seed=st.integers(0, 2**16))
def test_forward_and_backward_match_recurrence(device, op, T, K, V, strength, l2, in_op_gate,
                                               with_state, seed):
    require_delta_kernel(device)
    q, k, v, g, beta, h0 = _inputs(2, T, 2, K, V, strength, seed, device=device)
    gen = torch.Generator().manual_seed(seed + 7)
    A_log = torch.randn(2, generator=gen, dtype=torch.float64).to(device) if in_op_gate else None
    dt_bias = torch.randn(2 * K, generator=gen, dtype=torch.float64).to(device) if in_op_gate else None
    tensors = [q, k, v, g, beta] + ([h0] if with_state else []) + ([A_log, dt_bias] if in_op_gate else [])
    grads = []
    for fn in (OPS[op], naive_recurrent_gated_delta):
        xs = [x.clone().requires_grad_() for x in tensors]
        it = iter(xs[5:])
        h0_ = next(it) if with_state else None
        a_, d_ = (next(it), next(it)) if in_op_gate else (None, None)
        o, ht = fn(*xs[:5], scale=0.4, initial_state=h0_, output_final_state=True,
                   use_qk_l2norm_in_kernel=l2, A_log=a_, dt_bias=d_)
        grads.append((o, ht, torch.autograd.grad(o.square().sum() + ht.sum(), xs)))
    (o, ht, got), (ro, rh, want) = grads
    assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10
    for a, b in zip(got, want):
        assert rel_err(a, b) < 1e-9


@pytest.mark.parametrize("device", DEVICES)
@given(lengths=st.lists(st.integers(0, 70), min_size=1, max_size=4).filter(lambda l: sum(l) > 0),
       seed=st.integers(0, 2**16))
def test_varlen_and_continuity(device, lengths, seed):
    require_delta_kernel(device)
    T, N = sum(lengths), len(lengths)
    q, k, v, g, beta, h0 = _inputs(1, T, 2, 6, 5, 1.0, seed, device=device, n_states=N)
    cu = torch.tensor([0] + torch.tensor(lengths).cumsum(0).tolist(), device=device)
    o, ht = hk.chunk_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True, cu_seqlens=cu)
    ro, rh = naive_recurrent_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True,
                                         cu_seqlens=cu)
    assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10
    # two calls chained through the state equal one call
    qq, kk, vv, gg, bb, hh = _inputs(2, 90, 2, 6, 5, 1.0, seed, device=device)
    full, hf = hk.chunk_gated_delta(qq, kk, vv, gg, bb, initial_state=hh, output_final_state=True)
    a, ha = hk.chunk_gated_delta(*(x[:, :37] for x in (qq, kk, vv, gg, bb)), initial_state=hh,
                                 output_final_state=True)
    b, hb = hk.chunk_gated_delta(*(x[:, 37:] for x in (qq, kk, vv, gg, bb)), initial_state=ha,
                                 output_final_state=True)
    assert rel_err(torch.cat([a, b], 1), full) < 1e-10 and rel_err(hb, hf) < 1e-10


def test_low_precision_and_step():
    q, k, v, g, beta, h0 = _inputs(2, 50, 2, 16, 16, 1.0, 1, dtype=torch.bfloat16)
    o, ht = hk.chunk_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True)
    ro, rh = naive_recurrent_gated_delta(*(x.double() for x in (q, k, v, g, beta)),
                                         initial_state=h0.double(), output_final_state=True)
    assert o.dtype == torch.bfloat16 and ht.dtype == torch.float32
    assert rel_err(o, ro) < 2e-2 and rel_err(ht, rh) < 1e-2
    state = h0.clone()
    outs = [hk.gated_delta_step(*(x[:, t : t + 5] for x in (q, k, v, g, beta)), state) for t in range(0, 50, 5)]
    assert rel_err(torch.cat(outs, 1), ro) < 2e-2 and rel_err(state, rh) < 1e-2


def test_gradcheck_opcheck_compile():
    q, k, v, g, beta, h0 = _inputs(1, 9, 2, 3, 2, 1.0, 2)
    xs = [x.clone().requires_grad_() for x in (q, k, v, g, beta, h0)]
    f = lambda q, k, v, g, b, h: hk.chunk_gated_delta(q, k, v, g, b, initial_state=h, output_final_state=True)  # noqa: E731
    assert torch.autograd.gradcheck(f, xs)
    q, k, v, g, beta, h0 = _inputs(2, 70, 2, 8, 6, 1.0, 3, dtype=torch.float32)
    op = torch.ops.horizonstream.gated_delta_fwd
    torch.library.opcheck(op, (q, k, v, g, beta, 0.3, h0, None))
    torch.library.opcheck(op, tuple(x.clone().requires_grad_() if i in (0, 1, 2, 3, 4, 6) else x
                                    for i, x in enumerate((q, k, v, g, beta, 0.3, h0, None))))
    torch.library.opcheck(torch.ops.horizonstream.gated_delta_bwd,
                          (q, k, v, g, beta, torch.randn_like(v), h0.clone(), 0.3, h0, None))
    torch.library.opcheck(torch.ops.horizonstream.gated_delta_step_,
                          (q, k, v, g, beta, h0.clone(), 0.3), test_utils=("test_schema", "test_faketensor"))
    state, state_ref = h0.clone(), h0.clone()
    step = torch.compile(lambda *a: hk.gated_delta_step(*a), fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(step(q, k, v, g, beta, state),
                               hk.gated_delta_step(q, k, v, g, beta, state_ref, backend="reference"))
    torch.testing.assert_close(state, state_ref)
    A_log, dt_bias = torch.randn(2), torch.randn(16)
    fn = lambda *a: hk.chunk_gated_delta(*a, use_qk_l2norm_in_kernel=True, A_log=A_log, dt_bias=dt_bias)[0]  # noqa: E731
    compiled = torch.compile(fn, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(q, k, v, g, beta), fn(q, k, v, g, beta))


def test_bad_inputs():
    q, k, v, g, beta, h0 = _inputs(1, 10, 2, 4, 3, 1.0, 0, dtype=torch.float32)
    with pytest.raises(ValueError, match=r"'beta' must have shape \[B, T, H\] = \[1, 10, 2\]"):
        hk.chunk_gated_delta(q, k, v, g, beta[:, :5])
    with pytest.raises(ValueError, match=r"'A_log' must have shape \[H\] = \[2\]"):
        hk.chunk_gated_delta(q, k, v, g, beta, A_log=torch.zeros(3))
    with pytest.raises(ValueError, match=r"'dt_bias' needs A_log"):
        hk.chunk_gated_delta(q, k, v, g, beta, dt_bias=torch.zeros(8))
    with pytest.raises(ValueError, match=r"'dt_bias' must have shape \[H·K\] = \[8\]"):
        hk.chunk_gated_delta(q, k, v, g, beta, A_log=torch.zeros(2), dt_bias=torch.zeros(4))
    with pytest.raises(ValueError, match=r"'initial_state' must have shape"):
        hk.chunk_gated_delta(q, k, v, g, beta, initial_state=torch.zeros(1, 2, 3, 4))
    with pytest.raises(TypeError, match=r"'state' must have dtype in \(float32\)"):
        hk.gated_delta_step(q, k, v, g, beta, h0.double())
    with pytest.raises(ValueError, match=r"must be contiguous"):
        hk.gated_delta_step(q, k, v, g, beta, h0.transpose(2, 3).contiguous().transpose(2, 3))
    with pytest.raises(RuntimeError, match=r"has no autograd"):
        hk.gated_delta_step(q.requires_grad_(), k, v, g, beta, h0)


def test_reference_backend_matches_kernel():
    q, k, v, g, beta, h0 = _inputs(1, 80, 2, 8, 6, 1.0, 4)
    A_log, dt_bias = torch.randn(2, dtype=torch.float64), torch.randn(16, dtype=torch.float64)
    kw = dict(initial_state=h0, output_final_state=True, use_qk_l2norm_in_kernel=True,
              A_log=A_log, dt_bias=dt_bias)
    for fn in (hk.chunk_gated_delta, hk.fused_recurrent_gated_delta):
        o, ht = fn(q, k, v, g, beta, **kw)
        ro, rh = fn(q, k, v, g, beta, backend="reference", **kw)
        assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10


# ---- fla chunk_kda keywords (swap by import)


@pytest.mark.parametrize("op", sorted(OPS))
def test_fla_keywords_of_the_documented_call(op):
    """fla's documented chunk_kda call (keywords only, use_gate_in_kernel=True) runs and equals
    this op's own spelling of the same gate."""
    q, k, v, g, beta, h0 = _inputs(2, 70, 2, 8, 5, 1.0, 4)
    A_log, dt_bias = torch.randn(2, dtype=torch.float64), torch.randn(16, dtype=torch.float64)
    fn = OPS[op]
    o, ht = fn(q=q, k=k, v=v, g=g, beta=beta, initial_state=h0, output_final_state=True,
               use_qk_l2norm_in_kernel=True, use_gate_in_kernel=True, A_log=A_log, dt_bias=dt_bias,
               disable_recompute=True, chunk_size=64)
    ro, rh = naive_recurrent_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True,
                                         use_qk_l2norm_in_kernel=True, A_log=A_log, dt_bias=dt_bias)
    assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10


def test_fla_beta_sigmoid_and_negative_eigenvalues():
    q, k, v, g, beta, h0 = _inputs(1, 40, 2, 6, 4, 1.0, 5)
    logits = torch.randn_like(beta)
    for neg, mul in ((False, 1.0), (True, 2.0)):
        o, _ = hk.chunk_gated_delta(q, k, v, g, logits, use_beta_sigmoid_in_kernel=True, allow_neg_eigval=neg)
        ro, _ = naive_recurrent_gated_delta(q, k, v, g, torch.sigmoid(logits) * mul)
        assert rel_err(o, ro) < 1e-10
    with pytest.raises(ValueError, match="allow_neg_eigval=True needs use_beta_sigmoid_in_kernel=True"):
        hk.chunk_gated_delta(q, k, v, g, beta, allow_neg_eigval=True)


@pytest.mark.parametrize("with_A_log", [False, True])
def test_fla_bounded_gate(with_A_log):
    """lower_bound: g ← lower_bound · sigmoid(exp(A_log) · (g + dt_bias)), gradients included."""
    q, k, v, graw, beta, h0 = _inputs(1, 30, 2, 4, 3, 1.0, 6)
    A_log = torch.randn(2, dtype=torch.float64) * 0.3 if with_A_log else None
    dt_bias = torch.randn(8, dtype=torch.float64)
    x = graw + dt_bias.view(2, 4)
    if with_A_log:
        x = A_log.exp().view(2, 1) * x
    want, _ = naive_recurrent_gated_delta(q, k, v, -3.0 * torch.sigmoid(x), beta)
    got, _ = hk.chunk_gated_delta(q, k, v, graw, beta, use_gate_in_kernel=True, A_log=A_log,
                                  dt_bias=dt_bias, safe_gate=True, lower_bound=-3.0)
    assert rel_err(got, want) < 1e-10
    leaves = [x.clone().requires_grad_() for x in (q, k, v, graw, beta, dt_bias)]
    f = lambda q, k, v, g, b, dt: hk.chunk_gated_delta(  # noqa: E731
        q, k, v, g, b, use_gate_in_kernel=True, A_log=A_log, dt_bias=dt, lower_bound=-3.0)[0]
    assert torch.autograd.gradcheck(f, leaves)


def test_fla_keyword_errors():
    q, k, v, g, beta, h0 = _inputs(1, 10, 2, 4, 3, 1.0, 7)
    A_log = torch.zeros(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="need use_gate_in_kernel=True"):
        hk.chunk_gated_delta(q, k, v, g, beta, use_gate_in_kernel=False, A_log=A_log)
    with pytest.raises(ValueError, match="use_gate_in_kernel=True needs A_log"):
        hk.chunk_gated_delta(q, k, v, g, beta, use_gate_in_kernel=True)
    with pytest.raises(ValueError, match=r"lower_bound must be in \[-5, 0\)"):
        hk.chunk_gated_delta(q, k, v, g, beta, use_gate_in_kernel=True, safe_gate=True, lower_bound=-7.0)
    with pytest.raises(ValueError, match="safe_gate=True with the in-op gate needs lower_bound"):
        hk.chunk_gated_delta(q, k, v, g, beta, use_gate_in_kernel=True, A_log=A_log, safe_gate=True)
    with pytest.raises(ValueError, match="64-token chunks"):
        hk.chunk_gated_delta(q, k, v, g, beta, chunk_size=32)
    with pytest.raises(NotImplementedError, match="return_intermediate_states=True"):
        hk.fused_recurrent_gated_delta(q, k, v, g, beta, return_intermediate_states=True)
    with pytest.raises(ValueError, match="not both"):
        hk.chunk_gated_delta(q, k, v, g, beta, state_v_first=True, transpose_state_layout=True)
    with pytest.raises(TypeError, match="unexpected keyword argument 'not_an_option'"):
        hk.chunk_gated_delta(q, k, v, g, beta, not_an_option=1)
    # defaults of the unsupported ones are fine
    hk.chunk_gated_delta(q, k, v, g, beta, state_v_first=False, use_graph=False, cp_context=None)


def test_prepare_op_gradients_and_registration():
    """horizonstream::gated_delta_prepare (the fused in-op norm and gate; CUDA kernel in
    csrc/cuda/gated_delta_prepare.cu): its backward formula by fp64 gradcheck on the CPU
    kernel, and opcheck of schema, fake kernel and autograd registration."""
    op = torch.ops.horizonstream.gated_delta_prepare
    gen = torch.Generator().manual_seed(3)
    q, k, g = (torch.randn(2, 5, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True) for _ in range(3))
    A_log = torch.randn(3, generator=gen, dtype=torch.float64, requires_grad=True)
    dt_bias = torch.randn(12, generator=gen, dtype=torch.float64, requires_grad=True)
    for l2, gate in ((True, True), (True, False), (False, True)):
        def f(q, k, g, A, dt, l2=l2, gate=gate):
            outs = op(q, k, g, A if gate else None, dt if gate else None, l2, gate)
            return tuple(t for t in outs if t.numel())
        assert torch.autograd.gradcheck(f, (q, k, g, A_log, dt_bias))
    torch.library.opcheck(op, (q, k, g, A_log, dt_bias, True, True))
    torch.library.opcheck(op, (q.detach().float(), k.detach().float(), g.detach().float(),
                               A_log.detach().float(), None, True, True))


@pytest.mark.parametrize("op", sorted(OPS))
@pytest.mark.parametrize("name", ["state_v_first", "transpose_state_layout"])
def test_state_v_first_is_the_transposed_state(op, name):
    """fla's state_v_first=True (old name transpose_state_layout): initial_state and
    final_state as [N, H, V, K]."""
    q, k, v, g, beta, h0 = _inputs(2, 70, 2, 8, 6, 1.0, 11)
    o, ht = OPS[op](q, k, v, g, beta, initial_state=h0, output_final_state=True)
    o_vk, ht_vk = OPS[op](q, k, v, g, beta, initial_state=h0.transpose(-1, -2).contiguous(),
                          output_final_state=True, **{name: True})
    assert ht_vk.shape == (2, 2, 6, 8) and ht_vk.is_contiguous()
    torch.testing.assert_close(o_vk, o, rtol=0, atol=0)
    torch.testing.assert_close(ht_vk, ht.transpose(-1, -2), rtol=0, atol=0)
