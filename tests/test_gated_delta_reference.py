"""The chunked (UT-transform) reference of the gated delta rule against its recurrence
(kernels.md §2). The compiled kernels come with their issue; these references are what
they will be tested against."""
import torch
import torch.nn.functional as F
from hypothesis import given, strategies as st

from horizonstream_kernels.reference import chunk_gated_delta_reference, naive_recurrent_gated_delta
from horizonstream_kernels.reference.gated_delta import gate_from_logits, l2_normalize

from .gla_inputs import rel_err


def _inputs(B, T, H, K, V, strength, seed, n_states=None):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(s, generator=gen, dtype=torch.float64)  # noqa: E731
    q, k, v = r(B, T, H, K), r(B, T, H, K), r(B, T, H, V)
    g = F.logsigmoid(r(B, T, H, K)) * strength
    beta = torch.rand(B, T, H, generator=gen, dtype=torch.float64)
    h0 = r(n_states or B, H, K, V)
    return q, k, v, g, beta, h0


@given(T=st.sampled_from([1, 15, 16, 17, 64, 100]), K=st.integers(1, 12), V=st.integers(1, 10),
       strength=st.sampled_from([1e-4, 0.1, 1.0, 10.0]), l2=st.booleans(), in_op_gate=st.booleans(),
       chunk=st.sampled_from([16, 64]), seed=st.integers(0, 2**16))
def test_chunked_reference_matches_recurrence(T, K, V, strength, l2, in_op_gate, chunk, seed):
    q, k, v, g, beta, h0 = _inputs(2, T, 2, K, V, strength, seed)
    if not l2:
        k = l2_normalize(k)  # keep the delta rule contractive without the in-op norm
    gen = torch.Generator().manual_seed(seed + 1)
    A_log = torch.randn(2, generator=gen, dtype=torch.float64) if in_op_gate else None
    dt_bias = torch.randn(2 * K, generator=gen, dtype=torch.float64) if in_op_gate else None
    kw = dict(initial_state=h0, output_final_state=True, use_qk_l2norm_in_kernel=l2,
              A_log=A_log, dt_bias=dt_bias)
    o, ht = chunk_gated_delta_reference(q, k, v, g, beta, chunk_size=chunk, **kw)
    ro, rh = naive_recurrent_gated_delta(q, k, v, g, beta, **kw)
    assert rel_err(o, ro) < 1e-10 and rel_err(ht, rh) < 1e-10


@given(lengths=st.lists(st.integers(0, 40), min_size=1, max_size=4).filter(lambda l: sum(l) > 0),
       seed=st.integers(0, 2**16))
def test_varlen_equals_separate_calls(lengths, seed):
    T, N = sum(lengths), len(lengths)
    q, k, v, g, beta, h0 = _inputs(1, T, 2, 6, 5, 1.0, seed, n_states=N)
    k = l2_normalize(k)
    cu = torch.tensor([0] + torch.tensor(lengths).cumsum(0).tolist())
    o, ht = chunk_gated_delta_reference(q, k, v, g, beta, initial_state=h0, output_final_state=True,
                                        cu_seqlens=cu, chunk_size=16)
    for n in range(N):
        s, e = int(cu[n]), int(cu[n + 1])
        on, hn = naive_recurrent_gated_delta(*(x[:, s:e] for x in (q, k, v, g, beta)),
                                             initial_state=h0[n : n + 1], output_final_state=True)
        if e > s:
            assert rel_err(o[:, s:e], on) < 1e-10
        assert rel_err(ht[n : n + 1], hn) < 1e-10


def test_gradients_agree_including_gate_parameters():
    q, k, v, g, beta, h0 = _inputs(1, 40, 2, 4, 3, 1.0, seed=3)
    A_log = torch.randn(2, dtype=torch.float64)
    dt_bias = torch.randn(8, dtype=torch.float64)
    leaves = [x.requires_grad_() for x in (q, k, v, g, beta, h0, A_log, dt_bias)]
    grads = []
    for fn in (chunk_gated_delta_reference, naive_recurrent_gated_delta):
        o, ht = fn(*leaves[:5], initial_state=leaves[5], output_final_state=True,
                   use_qk_l2norm_in_kernel=True, A_log=leaves[6], dt_bias=leaves[7])
        grads.append(torch.autograd.grad(o.square().sum() + ht.sum(), leaves))
    for a, b in zip(*grads):
        assert rel_err(a, b) < 1e-9


def test_delta_rule_overwrites_with_beta_one():
    # β = 1, no decay, a unit key written twice: the second value replaces the first.
    k = torch.zeros(1, 2, 1, 3, dtype=torch.float64)
    k[..., 0] = 1.0
    v = torch.tensor([[[[1.0, 2.0]], [[5.0, -1.0]]]], dtype=torch.float64)
    q = k.clone()
    g = torch.zeros_like(k)
    beta = torch.ones(1, 2, 1, dtype=torch.float64)
    o, ht = chunk_gated_delta_reference(q, k, v, g, beta, scale=1.0, output_final_state=True)
    torch.testing.assert_close(o[0, 1, 0], v[0, 1, 0])
    torch.testing.assert_close(ht[0, 0, 0], v[0, 1, 0])


def test_gate_from_logits_formula():
    g = torch.randn(1, 3, 2, 4, dtype=torch.float64)
    A_log = torch.tensor([0.3, -1.0], dtype=torch.float64)
    dt_bias = torch.randn(8, dtype=torch.float64)
    want = -A_log.exp().view(2, 1) * F.softplus(g + dt_bias.view(2, 4))
    torch.testing.assert_close(gate_from_logits(g, A_log, dt_bias), want)
    assert (gate_from_logits(g, A_log, None) <= 0).all()
