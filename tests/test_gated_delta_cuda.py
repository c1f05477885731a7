"""CUDA kernels of chunk_gated_delta, fused_recurrent_gated_delta and gated_delta_step
(csrc/cuda/gated_delta.cu) against the fp64 token recurrence
(horizonstream_kernels.reference.naive_recurrent_gated_delta).

Every case runs only on a GPU with this build's CUDA kernels and skips cleanly elsewhere.
Errors are ‖out − ref‖ / ‖ref‖ with the reference in fp64 on the inputs rounded to the
kernel's dtype; outputs come from a NaN-poisoned allocator cache, so an element a kernel
forgets to write fails the comparison.

Gate strengths (per-token log decay ≈ 0.8·strength) reach both paths of the kernels'
decay factorisation: 16-row blocks on the tensor cores (weak to moderate, 1e-4 … 3) and
the exact pairwise fallback for tiles whose 16-token span leaves e^60 (8, 30, resets).
"""
import re

import pytest
import torch
import torch.nn.functional as F

import horizonstream_kernels as hk
from horizonstream_kernels import gd_trace
from horizonstream_kernels.reference import naive_recurrent_gated_delta

from .conftest import poison_cuda_cache, require_kernel
from .gla_inputs import rel_err

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
]

DTYPES = [torch.float32, torch.bfloat16, torch.float16]
FWD_TOL = {torch.float32: 2e-4, torch.bfloat16: 1.5e-2, torch.float16: 3e-3}


@pytest.fixture(autouse=True)
def _pre_run23_defaults(monkeypatch, request):
    """Run 23 (H100) made three choices the defaults: the output inside the forward walk
    (HORIZONSTREAM_GD_FUSED_OUTPUT), the walk beside the transform (GD_OVERLAP) and the split
    fp32 / fp16 state passes (GD_STATE32=auto). The tests here were written, and last passed on
    a GPU, against the former defaults, so they pin those three to their former values (their
    own tests set them as they need); test_the_defaults_* check the defaults themselves. (The
    fourth change, the compact transform for fp32 inputs under GD_PREP=auto, cannot be pinned
    without pinning the bf16 transform too: so the fp32 cases here run it where they ran the
    fp64-gate one in run 23, which passed its own fp32 cases, GD_PREP=fp32, at K = 64 and 128.)
    Likewise HORIZONSTREAM_GD_SAVE_SCRATCH (on since run 29: the autograd forward keeps the
    scratch and the backward reads it): the tests of the backward's own passes (its recomputed
    transform and walk, its streams) pin it off; test_saving_* compare the two backwards."""
    name = request.node.name
    if not name.startswith("test_the_defaults"):
        monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "off")
        monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "off")
        monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "tf32")
        if not name.startswith("test_saving"):
            monkeypatch.setenv("HORIZONSTREAM_GD_SAVE_SCRATCH", "off")
BWD_TOL = {torch.float32: 1e-3, torch.bfloat16: 3e-2, torch.float16: 8e-3}


def _inputs(B, T, H, K, V, strength, dtype, seed, n_states=None, gate_mode="plain"):
    gen = torch.Generator(device="cuda").manual_seed(seed)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    q, k, v = r(B, T, H, K), r(B, T, H, K), r(B, T, H, V)
    k = F.normalize(k, dim=-1)  # keeps the delta rule contractive without the in-op norm
    g = F.logsigmoid(r(B, T, H, K)) * strength
    if gate_mode == "resets":  # hard forgets: −inf, −1000 and −60 gates on some tokens
        u = torch.rand(B, T, H, 1, device="cuda", generator=gen).expand_as(g)
        g = torch.where(u < 0.05, torch.full_like(g, float("-inf")), g)
        g = torch.where((u > 0.05) & (u < 0.08), torch.full_like(g, -1000.0), g)
        g = torch.where((u > 0.08) & (u < 0.12), torch.full_like(g, -60.0), g)
    beta = torch.rand(B, T, H, device="cuda", generator=gen)
    h0 = r(n_states or B, H, K, V) * 0.5
    return [x.to(dtype) for x in (q, k, v)] + [g, beta, h0]


# A packed batch: an empty sequence, a one-token one, partial chunks, two chunks and more.
PACKED_LENS = [70, 0, 1, 128, 63, 200]


def _packed(seed, dtype=torch.bfloat16, K=64, V=64, lens=PACKED_LENS, strength=1.0):
    """cu_seqlens over `lens` (PACKED_LENS) and _inputs for them (B = 1, H = 2, one initial state
    per sequence): (cu, [q, k, v, g, beta, h0])."""
    cu = torch.tensor([0] + list(torch.tensor(lens).cumsum(0)), device="cuda")
    return cu, _inputs(1, sum(lens), 2, K, V, strength, dtype, seed=seed, n_states=len(lens))


# a pack of long sequences (over 512 tokens each on average: the saved scratch takes it)
LONG_PACKED_LENS = [2000, 0, 1, 500, 63]


def _cuda_kernels_run(fn):
    """fn()'s result and the names of the CUDA kernels it launched."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        out = fn()
        torch.cuda.synchronize()
    return out, [e.name for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA]


def _release_forward(raw):
    """chunk_gated_delta without gradients, with the release's flags (the in-op L2 norm and the
    A_log / dt_bias gate: the fused-prepare forward), on a _raw_gate_inputs tuple: (o, ht)."""
    q, k, v, graw, beta, A_log, dt_bias, h0 = raw
    with torch.no_grad():
        return hk.chunk_gated_delta(q, k, v, graw, beta, initial_state=h0, output_final_state=True,
                                    use_qk_l2norm_in_kernel=True, A_log=A_log, dt_bias=dt_bias)


def _forward_with(monkeypatch, inputs, cu, env):
    """chunk_gated_delta's (o, final state) without gradients on inputs = [q, k, v, g, beta, h0],
    with the environment variables `env` (a dict) set for this call only."""
    with monkeypatch.context() as mp:
        for key, val in env.items():
            mp.setenv(key, val)
        with torch.no_grad():
            return hk.chunk_gated_delta(*inputs[:5], initial_state=inputs[5], output_final_state=True, cu_seqlens=cu)


def _outputs_and_grads(monkeypatch, inputs, cu=None, env=None):
    """chunk_gated_delta's o and final state on inputs = [q, k, v, g, beta, h0], and the
    gradients of o.sum() + ‖ht‖² for all six, with the environment variables `env` (a dict)
    set for this call only."""
    with monkeypatch.context() as mp:
        for key, val in (env or {}).items():
            mp.setenv(key, val)
        leaves = [x.clone().requires_grad_() for x in inputs]
        o, ht = hk.chunk_gated_delta(*leaves[:5], initial_state=leaves[5], output_final_state=True, cu_seqlens=cu)
        poison_cuda_cache("cuda")
        return (o, ht) + torch.autograd.grad(o.float().sum() + (ht * ht).sum(), leaves)


def _check(dtype, q, k, v, g, beta, h0, cu=None, with_state=True, dht_too=True,
           op=hk.chunk_gated_delta, **kw):
    """Forward and all gradients of `op` (the chunked or the token kernel) vs the fp64
    recurrence."""
    tensors = [q, k, v, g, beta] + ([h0] if with_state else [])
    leaves = [x.clone().requires_grad_() for x in tensors]
    leaves64 = [x.detach().double().requires_grad_() for x in tensors]

    def run(fn, xs):
        return fn(*xs[:5], scale=0.3, initial_state=xs[5] if with_state else None,
                  output_final_state=True, cu_seqlens=cu, **kw)

    poison_cuda_cache("cuda")
    o, ht = run(op, leaves)
    ro, rh = run(naive_recurrent_gated_delta, leaves64)
    assert o.dtype == v.dtype and ht.dtype == torch.float32
    assert torch.isfinite(o).all() and torch.isfinite(ht).all()
    assert rel_err(o, ro) < FWD_TOL[dtype], ("o", rel_err(o, ro))
    assert rel_err(ht, rh) < FWD_TOL[dtype], ("ht", rel_err(ht, rh))
    gen = torch.Generator(device="cuda").manual_seed(1)
    do = torch.randn(ro.shape, device="cuda", generator=gen, dtype=torch.float64)
    dht = torch.randn(rh.shape, device="cuda", generator=gen, dtype=torch.float64)
    loss = lambda o_, h_: (o_.double() * do).sum() + ((h_.double() * dht).sum() if dht_too else 0)  # noqa: E731
    poison_cuda_cache("cuda")
    got = torch.autograd.grad(loss(o, ht), leaves)
    want = torch.autograd.grad(loss(ro, rh), leaves64)
    names = ["q", "k", "v", "g", "beta", "h0"]
    for name, x, a, b in zip(names, leaves, got, want):
        assert a.dtype == x.dtype, name
        assert torch.isfinite(a).all(), name
        if name == "g":
            # dg is a reverse cumulative sum of q⊙dq − k⊙dk terms: measure against them
            ref = (leaves64[0] * want[0]).norm() + (leaves64[1] * want[1]).norm()
            err = float(((a.double() - b).norm() / ref).detach())
        else:
            err = rel_err(a, b)
        assert err < BWD_TOL[dtype], (name, err)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("T", [1, 63, 64, 65, 200])
@pytest.mark.parametrize("strength", [1e-4, 1.5, 8.0])
def test_matches_recurrence(dtype, T, strength):
    require_kernel("cuda")
    _check(dtype, *_inputs(2, T, 3, 64, 64, strength, dtype, seed=T * 13 + int(strength * 10)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
@pytest.mark.parametrize("K,V", [(32, 48), (100, 64), (128, 128), (64, 200), (256, 256)])
def test_head_dims(dtype, K, V):
    require_kernel("cuda")
    _check(dtype, *_inputs(1, 150, 2, K, V, 1.0, dtype, seed=K + V))


@pytest.mark.parametrize("strength,mode", [(3.0, "plain"), (30.0, "plain"), (0.5, "resets")])
def test_strong_decay_and_resets(strength, mode):
    require_kernel("cuda")
    _check(torch.float32, *_inputs(2, 300, 2, 64, 64, strength, torch.float32, seed=7, gate_mode=mode))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_varlen(dtype):
    require_kernel("cuda")
    cu, (q, k, v, g, beta, h0) = _packed(3, dtype)
    _check(dtype, q, k, v, g, beta, h0, cu=cu)


@pytest.mark.parametrize("with_state", [False, True])
def test_without_state_or_final_gradient(with_state):
    require_kernel("cuda")
    _check(torch.float32, *_inputs(2, 130, 2, 64, 64, 1.0, torch.float32, seed=5),
           with_state=with_state, dht_too=with_state)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_in_op_norm_and_gate(dtype):
    """use_qk_l2norm_in_kernel and the A_log/dt_bias gate (applied in PyTorch around the op)
    with the benchmark's KDA initialisation: weak to strong decay per channel."""
    require_kernel("cuda")
    B, T, H, K = 1, 333, 4, 64
    gen = torch.Generator(device="cuda").manual_seed(9)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    q, k, v = (r(B, T, H, K).to(dtype) for _ in range(3))
    graw = r(B, T, H, K)
    beta = torch.sigmoid(r(B, T, H))
    A_log = torch.empty(H, device="cuda").uniform_(1, 16, generator=gen).log()
    dt = torch.exp(torch.empty(H * K, device="cuda").uniform_(0, 1, generator=gen) * 4.6 - 6.9)
    dt_bias = dt + torch.log(-torch.expm1(-dt))
    leaves = [x.clone().requires_grad_() for x in (q, k, v, graw, beta, A_log, dt_bias)]
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, graw, beta, A_log, dt_bias)]
    kw = dict(scale=None, output_final_state=True, use_qk_l2norm_in_kernel=True)
    poison_cuda_cache("cuda")
    o, ht = hk.chunk_gated_delta(*leaves[:5], A_log=leaves[5], dt_bias=leaves[6], **kw)
    ro, rh = naive_recurrent_gated_delta(*leaves64[:5], A_log=leaves64[5], dt_bias=leaves64[6], **kw)
    assert rel_err(o, ro) < FWD_TOL[dtype] and rel_err(ht, rh) < FWD_TOL[dtype]
    do = torch.randn_like(ro)
    got = torch.autograd.grad((o.double() * do).sum(), leaves)
    want = torch.autograd.grad((ro * do).sum(), leaves64)
    for name, a, b in zip(["q", "k", "v", "g", "beta", "A_log", "dt_bias"], got, want):
        assert rel_err(a, b) < BWD_TOL[dtype], (name, rel_err(a, b))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_many_sequences_take_the_one_stage_state_pass(dtype):
    """B·H = 320 blocks (≥ 2 per SM on an H100/H200): the state pass runs its one-stage
    layout (copy, wait, compute) instead of the prefetching two-stage one."""
    require_kernel("cuda")
    _check(dtype, *_inputs(40, 130, 8, 64, 64, 1.0, dtype, seed=17))


def test_long_sequence_state_pass():
    require_kernel("cuda")
    q, k, v, g, beta, h0 = _inputs(1, 5000, 2, 64, 64, 0.3, torch.bfloat16, seed=11)
    o, ht = hk.chunk_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True)
    ro, rh = naive_recurrent_gated_delta(*(x.double() for x in (q, k, v, g, beta)),
                                         initial_state=h0.double(), output_final_state=True)
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16] and rel_err(ht, rh) < FWD_TOL[torch.bfloat16]


# HORIZONSTREAM_GD_STATE_COLS=16 | 64: the serial state passes (forward and reverse) in 64×16
# state tiles, four blocks per (sequence, head) and V tile, or in 64×64 tiles, forced either
# way (the default, auto, picks 16 for few (sequence, head) pairs, so most cases here would
# take it): every head dim, a V that is not a multiple of 16, varlen with empty sequences,
# both stage layouts, strong decay and resets.
STATE16_CASES = [
    # (B, T, H, K, V, strength, gate_mode, dtype)
    (2, 200, 3, 64, 64, 1.5, "plain", torch.float32),
    (2, 200, 3, 64, 64, 1.5, "plain", torch.bfloat16),
    (1, 150, 2, 32, 48, 1.0, "plain", torch.float32),
    (1, 150, 2, 128, 128, 1.0, "plain", torch.bfloat16),
    (1, 150, 2, 64, 200, 1.0, "plain", torch.float32),
    (1, 150, 2, 256, 256, 1.0, "plain", torch.float32),
    (2, 300, 2, 64, 64, 0.5, "resets", torch.float32),
    (40, 130, 8, 64, 64, 1.0, "plain", torch.bfloat16),  # one-stage layout (many blocks)
    (2, 65, 2, 64, 40, 8.0, "plain", torch.float16),
]


@pytest.mark.parametrize("cols", ["16", "64"])
@pytest.mark.parametrize("B,T,H,K,V,strength,mode,dtype", STATE16_CASES)
def test_state_pass_widths(monkeypatch, cols, B, T, H, K, V, strength, mode, dtype):
    require_kernel("cuda")
    # the widths are the TF32 pass's: auto would take the bf16 pass for these few pairs (and
    # GD_STATE32's auto the split one for fp32 / fp16 inputs)
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "tf32")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "tf32")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE_COLS", cols)
    _check(dtype, *_inputs(B, T, H, K, V, strength, dtype, seed=B * T + K + V, gate_mode=mode))


@pytest.mark.parametrize("cols", ["16", "64"])
def test_state_pass_widths_varlen_and_long_stream(monkeypatch, cols):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "tf32")  # as above: the TF32 pass's widths
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "tf32")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE_COLS", cols)
    cu, xs = _packed(3)
    _check(torch.bfloat16, *xs, cu=cu)
    # the empty sequence's final state with no initial state: the zeroed state is stored with
    # no barrier in between, so the same threads must write and store it
    _check(torch.bfloat16, *xs, cu=cu, with_state=False)
    # a final state unused by the loss (autograd hands the op zeros for dht)
    _check(torch.bfloat16, *xs, cu=cu, dht_too=False)
    xs = _inputs(1, 3000, 2, 64, 64, 0.3, torch.bfloat16, seed=11)
    outs = []
    for width in ("16", "64", "auto"):
        monkeypatch.setenv("HORIZONSTREAM_GD_STATE_COLS", width)
        outs.append(hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True))
    # same arithmetic per state column: the two layouts agree to fp32 rounding; auto takes 16
    # for 2 (sequence, head) pairs: bit for bit the 16-column result
    assert rel_err(outs[0][0], outs[1][0]) < 1e-3 and rel_err(outs[0][1], outs[1][1]) < 1e-4
    assert torch.equal(outs[2][0], outs[0][0]) and torch.equal(outs[2][1], outs[0][1])
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE_COLS", "32")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_STATE_COLS must be auto, 64 or 16, got '32'"):
        hk.chunk_gated_delta(*xs[:5])


# HORIZONSTREAM_GD_STATE=bf16 (auto's choice for few (sequence, head) pairs): the forward op's
# state pass on bf16 tensor cores (gated_delta_state16.cuh; bf16, K = 64, V a multiple of 16),
# against the fp64 recurrence with the bf16 bounds: several 16-column blocks, one, varlen with an empty sequence and no initial
# state, a partial last chunk, strong decay with resets, a long stream. The gradients come
# from the TF32 recomputation (the backward does not take it).
STATE_BF16_CASES = [
    # (B, T, H, V, strength, gate_mode, with_state)
    (2, 200, 3, 64, 1.5, "plain", True),
    (1, 150, 2, 16, 1.0, "plain", True),
    (1, 130, 2, 48, 1.0, "plain", False),
    (2, 300, 2, 64, 0.5, "resets", True),
    (2, 65, 2, 32, 8.0, "plain", True),
    (1, 3000, 2, 64, 0.3, "plain", True),
]


@pytest.mark.parametrize("B,T,H,V,strength,mode,with_state", STATE_BF16_CASES)
def test_bf16_state_pass(monkeypatch, B, T, H, V, strength, mode, with_state):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "bf16")
    xs = _inputs(B, T, H, 64, V, strength, torch.bfloat16, seed=B * T + V, gate_mode=mode)
    _check(torch.bfloat16, *xs, with_state=with_state)


def test_bf16_state_pass_varlen_and_bad_value(monkeypatch):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "bf16")
    cu, xs = _packed(5)
    _check(torch.bfloat16, *xs, cu=cu)
    _check(torch.bfloat16, *xs, cu=cu, with_state=False)
    # against the TF32 pass: the same function, bf16 rounding apart
    o16, h16 = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True, cu_seqlens=cu)
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "tf32")
    o32, h32 = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True, cu_seqlens=cu)
    assert rel_err(o16, o32) < FWD_TOL[torch.bfloat16] and rel_err(h16, h32) < FWD_TOL[torch.bfloat16]
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "fast")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_STATE must be auto, tf32 or bf16, got 'fast'"):
        hk.chunk_gated_delta(*xs[:5])


@pytest.mark.parametrize("many_pairs", [False, True])
def test_auto_state_pass_choice(monkeypatch, many_pairs):
    """auto (the default) takes the bf16 state pass for bf16 inputs when the (sequence, head)
    pairs are at most half the SMs, the TF32 one otherwise: bit for bit the forced choice."""
    require_kernel("cuda")
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    H = sms if many_pairs else 2
    xs = _inputs(1, 130, H, 64, 32, 1.0, torch.bfloat16, seed=H)
    outs = {}
    for choice in ("auto", "tf32", "bf16"):
        monkeypatch.setenv("HORIZONSTREAM_GD_STATE", choice)
        outs[choice] = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True)
    expected = outs["tf32" if many_pairs else "bf16"]
    assert torch.equal(outs["auto"][0], expected[0]) and torch.equal(outs["auto"][1], expected[1])
    # the two passes differ (bf16 against TF32 operands), or the test could not tell them apart
    assert not torch.equal(outs["tf32"][0], outs["bf16"][0])


# HORIZONSTREAM_GD_PREP=fp32: the prep kernel's compact layout (cumulative gates in fp32, Tinv
# over the k tile; bf16 and fp16 inputs) in the forward and the backward's recomputation,
# against the fp64 recurrence: K over two tiles, a partial chunk, strong decay with resets
# (the exact pairwise path), weak decay over a long stream, varlen with an empty sequence.
COMPACT_PREP_CASES = [
    # (B, T, H, K, V, strength, gate_mode)
    (2, 200, 3, 64, 64, 1.0, "plain"),
    (1, 150, 2, 128, 64, 1.5, "plain"),
    (2, 300, 2, 64, 32, 0.5, "resets"),
    (2, 65, 2, 64, 64, 8.0, "plain"),
    (1, 3000, 2, 64, 64, 0.05, "plain"),
]


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32], ids=str)
@pytest.mark.parametrize("B,T,H,K,V,strength,mode", COMPACT_PREP_CASES)
def test_compact_prep_layout(monkeypatch, dtype, B, T, H, K, V, strength, mode):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp32")
    _check(dtype, *_inputs(B, T, H, K, V, strength, dtype, seed=B * T + K, gate_mode=mode))


def test_compact_prep_varlen_against_the_default_and_bad_value(monkeypatch):
    require_kernel("cuda")
    cu, xs = _packed(17)
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp32")
    _check(torch.bfloat16, *xs, cu=cu)
    # against the default layout, with the TF32 state pass (the bf16 one can absorb the gates'
    # last-bit differences, and the check below must see which kernel ran)
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "tf32")
    o32, h32 = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True, cu_seqlens=cu)
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp64")
    o64, h64 = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True, cu_seqlens=cu)
    # the same function; the gates' cumulative sums differ by fp32 rounding only
    assert rel_err(o32, o64) < 1e-3 and rel_err(h32, h64) < 1e-4
    assert not torch.equal(h32, h64)  # the variable did select the other kernel
    # fp32 inputs take it too (since 2026-12-14): against the fp64 layout, to fp32 rounding of
    # the cumulative gates (the emulation: ~3e-7 at the release length) and, since run 36, the
    # bf16x3 W and U (within ~2e-6 of 3×TF32's), and it did run
    xf = [x.float() if x.is_floating_point() else x for x in xs]
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp32")
    a, names = _cuda_kernels_run(
        lambda: hk.chunk_gated_delta(*xf[:5], initial_state=xf[5], output_final_state=True, cu_seqlens=cu))
    assert any("gd_prep_compact_kernel" in n for n in names), names
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp64")
    b = hk.chunk_gated_delta(*xf[:5], initial_state=xf[5], output_final_state=True, cu_seqlens=cu)
    assert rel_err(a[0], b[0]) < 1e-4 and rel_err(a[1], b[1]) < 1e-4
    assert not torch.equal(a[1], b[1])
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp16")
    for inputs in (xs, xf):  # checked for every dtype, whether or not it applies
        with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_PREP must be auto, fp64, fp32 or bf16, got 'fp16'"):
            hk.chunk_gated_delta(*inputs[:5])


# HORIZONSTREAM_GD_PREP=bf16 (and auto, the default, where it applies): the UT transform on
# bf16 tensor cores (gated_delta_prep16.cuh; bf16 inputs, K = 64, V a multiple of 8), forward and the backward's recomputation, against the
# fp64 recurrence: a partial chunk, resets (−inf, −1000, −60 gates), strong decay (the exact
# pairwise path), weak decay over a long stream, V over several 64-column tiles and below one.
PREP16_CASES = [
    # (B, T, H, K, V, strength, gate_mode)
    (2, 200, 3, 64, 64, 1.0, "plain"),
    (2, 300, 2, 64, 32, 0.5, "resets"),
    (2, 65, 2, 64, 64, 8.0, "plain"),
    (1, 3000, 2, 64, 64, 0.05, "plain"),
    (1, 130, 2, 64, 136, 1.0, "plain"),
    (1, 100, 2, 64, 24, 2.0, "plain"),
]


@pytest.mark.parametrize("B,T,H,K,V,strength,mode", PREP16_CASES)
def test_bf16_prep(monkeypatch, B, T, H, K, V, strength, mode):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "bf16")
    _check(torch.bfloat16, *_inputs(B, T, H, K, V, strength, torch.bfloat16, seed=B * T + V, gate_mode=mode))


def test_bf16_prep_varlen_against_the_default_and_where_it_applies(monkeypatch):
    require_kernel("cuda")
    cu, xs = _packed(23)
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "bf16")
    _check(torch.bfloat16, *xs, cu=cu)

    def run(prep, inputs):
        monkeypatch.setenv("HORIZONSTREAM_GD_PREP", prep)
        return hk.chunk_gated_delta(*inputs[:5], initial_state=inputs[5], output_final_state=True, cu_seqlens=cu)

    # against the default kernel, with the TF32 state pass (the check below must see which
    # prep kernel ran): the same function, with bf16 instead of TF32 operands in the products
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "tf32")
    o16, h16 = run("bf16", xs)
    o64, h64 = run("fp64", xs)
    assert rel_err(o16, o64) < 1e-2 and rel_err(h16, h64) < 1e-2
    assert not torch.equal(h16, h64)
    for default in ("auto", ""):  # auto (and unset) is bf16 where it applies
        oa, ha = run(default, xs)
        assert torch.equal(oa, o16) and torch.equal(ha, h16)
    # inputs it does not cover take the fp64-gate kernel (auto: fp32 inputs the compact one since
    # run 23), bit for bit: fp16, fp32, K = 128, and rows that are not 16-byte aligned (a
    # contiguous view 2 bytes into its storage)
    others = [
        [x.half() if x.is_floating_point() and x.dtype == torch.bfloat16 else x for x in xs],
        [x.float() if x.is_floating_point() else x for x in xs],
    ]
    wide = _packed(24, K=128, V=64)[1]
    others.append(wide)
    shifted = []
    for x in xs[:3]:
        buf = torch.empty(x.numel() + 1, device="cuda", dtype=x.dtype)
        y = buf[1:].view(x.shape)
        y.copy_(x)
        assert y.is_contiguous() and y.data_ptr() % 16 != 0
        shifted.append(y)
    others.append(shifted + xs[3:])
    for inputs in others:
        a, b, c = run("bf16", inputs), run("fp64", inputs), run("auto", inputs)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
        want = run("fp32", inputs) if inputs[0].dtype == torch.float32 else b
        assert torch.equal(c[0], want[0]) and torch.equal(c[1], want[1])


# HORIZONSTREAM_GD_BWD_STATES=bf16: the backward's two state passes (the recomputed forward one
# and the reverse one) on gd_state16_kernel<false> / <true> (bf16 inputs, K = 64, V a multiple
# of 16), every gradient against the fp64 recurrence: resets, strong decay, a long stream,
# V over several 16-column blocks, with and without the final state's gradient.
BWD16_CASES = [
    # (B, T, H, K, V, strength, gate_mode, dht_too)
    (2, 200, 3, 64, 64, 1.0, "plain", True),
    (2, 300, 2, 64, 32, 0.5, "resets", True),
    (2, 65, 2, 64, 64, 8.0, "plain", False),
    (1, 3000, 2, 64, 64, 0.05, "plain", True),
    (1, 130, 2, 64, 48, 2.0, "plain", False),
]


@pytest.mark.parametrize("B,T,H,K,V,strength,mode,dht_too", BWD16_CASES)
def test_bf16_backward_state_passes(monkeypatch, B, T, H, K, V, strength, mode, dht_too):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", "bf16")
    _check(torch.bfloat16, *_inputs(B, T, H, K, V, strength, torch.bfloat16, seed=B * T + 3 * V, gate_mode=mode),
           dht_too=dht_too)


def test_bf16_backward_state_passes_varlen_and_where_they_apply(monkeypatch):
    require_kernel("cuda")
    cu, xs = _packed(29)
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", "bf16")
    _check(torch.bfloat16, *xs, cu=cu)

    def grads(choice, inputs, cu=cu):
        monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", choice)
        leaves = [x.clone().requires_grad_() for x in inputs[:5]] + [inputs[5].clone().requires_grad_()]
        o, ht = hk.chunk_gated_delta(*leaves[:5], initial_state=leaves[5], output_final_state=True, cu_seqlens=cu)
        return torch.autograd.grad(o.float().sum() + ht.sum(), leaves)

    # against the TF32 passes: the same gradients up to the bf16 operand rounding (dg against
    # the size of its q ⊙ dq − k ⊙ dk terms, as in _check)
    a, b = grads("bf16", xs), grads("tf32", xs)
    for i, (x, y) in enumerate(zip(a, b)):
        if i == 3:
            ref = (xs[0].float() * b[0].float()).norm() + (xs[1].float() * b[1].float()).norm()
            assert float((x.float() - y.float()).norm() / ref) < 2e-2
        else:
            assert rel_err(x, y) < 2e-2, i
    # both passes ran: dq reads the recomputed states (not the reverse pass), dh0 is the reverse
    # pass's result (not a function of the recomputed states)
    assert not torch.equal(a[0], b[0]) and not torch.equal(a[5], b[5])
    # inputs they do not cover take the TF32 passes, bit for bit: fp16, K = 128, V not a
    # multiple of 16
    others = [[x.half() if x.dtype == torch.bfloat16 else x for x in xs],
              _packed(30, K=128, V=64)[1],
              _packed(31, K=64, V=40)[1]]
    for inputs in others:
        for x, y in zip(grads("bf16", inputs), grads("tf32", inputs)):
            assert torch.equal(x, y)
    # auto: bf16 where the (sequence, head) pairs are at most half the SMs, TF32 beyond, bit for bit
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    wide = _inputs(sms, 70, 2, 64, 32, 1.0, torch.bfloat16, seed=33)  # 2·sms pairs, no cu_seqlens
    for inputs, cu_in, same_as in ((xs, cu, "bf16"), (wide, None, "tf32")):
        for x, y in zip(grads("auto", inputs, cu_in), grads(same_as, inputs, cu_in)):
            assert torch.equal(x, y)
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", "tf32")
    leaves = [x.clone().requires_grad_() for x in xs[:5]]
    o, _ = hk.chunk_gated_delta(*leaves, cu_seqlens=cu)
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", "fp16")  # read by the backward
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_BWD_STATES must be auto, tf32 or bf16, got 'fp16'"):
        o.float().sum().backward()


# HORIZONSTREAM_GD_BWD_STREAMS: the backward's reverse state pass on a second stream beside the
# recomputed forward one (auto = 2) or after it (1): the same kernels on the same inputs, so the
# same gradients bit for bit, with the bf16 and the TF32 state passes, dense and packed, also
# when the caller runs on a stream of its own; a bad value raises.
@pytest.mark.parametrize("states", ["bf16", "tf32"])
def test_backward_on_two_streams_is_the_one_stream_backward(monkeypatch, states):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", states)
    cu, packed = _packed(41)
    dense = _inputs(2, 700, 3, 64, 64, 1.0, torch.bfloat16, seed=42)

    def grads(streams, inputs, cu=None):
        monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STREAMS", streams)
        leaves = [x.clone().requires_grad_() for x in inputs]
        o, ht = hk.chunk_gated_delta(*leaves[:5], initial_state=leaves[5], output_final_state=True, cu_seqlens=cu)
        poison_cuda_cache("cuda")
        return torch.autograd.grad(o.float().sum() + (ht * ht).sum(), leaves)

    for inputs, cu_in in ((dense, None), (packed, cu)):
        one = grads("1", inputs, cu_in)
        for streams in ("2", "auto", ""):
            for a, b in zip(grads(streams, inputs, cu_in), one):
                assert torch.equal(a, b), streams
    user = torch.cuda.Stream()
    user.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(user):
        got = grads("2", dense)
    torch.cuda.current_stream().wait_stream(user)
    for a, b in zip(got, grads("1", dense)):
        assert torch.equal(a, b)
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STREAMS", "")
    leaves = [x.clone().requires_grad_() for x in dense[:5]]
    o, _ = hk.chunk_gated_delta(*leaves)
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STREAMS", "3")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_BWD_STREAMS must be auto, 1 or 2, got '3'"):
        o.float().sum().backward()


# HORIZONSTREAM_GD_STATE16_STAGES: the bf16 state passes with 3 or 4 copy stages in flight
# instead of 2: the same arithmetic in the same order, so the output, final state and every
# gradient bit for bit those of 2 stages, on walks shorter than the stages (1 and 2 chunks), a
# long one, and a packed batch with an empty sequence; a bad value raises.
def test_bf16_state_pass_stages_change_nothing(monkeypatch):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "bf16")
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", "bf16")
    cu, packed = _packed(51)
    cases = [(_inputs(1, 40, 2, 64, 32, 1.0, torch.bfloat16, seed=52), None),
             (_inputs(2, 100, 2, 64, 64, 1.0, torch.bfloat16, seed=53), None),
             (_inputs(1, 1500, 3, 64, 48, 0.3, torch.bfloat16, seed=54), None),
             (packed, cu)]

    def run(stages, inputs, cu):
        return _outputs_and_grads(monkeypatch, inputs, cu, {"HORIZONSTREAM_GD_STATE16_STAGES": stages})

    for inputs, cu_in in cases:
        two = run("2", inputs, cu_in)
        for stages in ("3", "4"):
            for a, b in zip(run(stages, inputs, cu_in), two):
                assert torch.equal(a, b), stages
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE16_STAGES", "5")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_STATE16_STAGES must be 2, 3 or 4, got '5'"):
        hk.chunk_gated_delta(*cases[1][0][:5])


# HORIZONSTREAM_GD_STATE32=bf16x3 (auto, the default since run 23, takes it where the pairs are few): the state passes of fp32 and fp16
# inputs (forward, the backward's recomputed forward, the reverse pass) on gd_state16_kernel's
# split form (bf16 hi + lo operands, three products), against the fp64 recurrence with the
# fp32 / fp16 bounds: several 16-column blocks, one, strong decay with resets, a partial chunk
# without the final state's gradient, weak decay over a long stream.
STATE32_CASES = [
    # (B, T, H, V, strength, gate_mode, dht_too, dtype)
    (2, 200, 3, 64, 1.5, "plain", True, torch.float32),
    (1, 150, 2, 16, 1.0, "plain", True, torch.float32),
    (2, 300, 2, 64, 0.5, "resets", True, torch.float32),
    (2, 65, 2, 32, 8.0, "plain", False, torch.float32),
    (1, 3000, 2, 64, 0.05, "plain", True, torch.float32),
    (2, 200, 2, 64, 1.0, "plain", True, torch.float16),
]


def _template_args(names, kernel, count):
    """The template arguments (strings) of every launch of `kernel` in profiler kernel names,
    each list checked to have `count` of them."""
    found = []
    for n in names:
        m = re.search(kernel + r"<([^>]*)>", n)
        if m:
            args = [a.strip() for a in m.group(1).split(",")]
            assert len(args) == count, n
            found.append(args)
    return found


def _is_true(arg):
    return arg in ("true", "1")


def _state16_kinds(names):
    """The (kSplit, kW16) template arguments of every gd_state16_kernel launch in profiler
    kernel names (gd_state16_kernel<kReverse, kStages, kSplit, kW16, kOut, kDirect, kGroups>)."""
    return [(_is_true(a[2]), _is_true(a[3])) for a in _template_args(names, "gd_state16_kernel", 7)]


def _state16_fused_outputs(names):
    """The kOut template argument of every gd_state16_kernel launch in profiler kernel names
    (gd_state16_kernel<kReverse, kStages, kSplit, kW16, kOut, kDirect, kGroups>)."""
    return [m.group(1).split(",")[4].strip() in ("true", "1")
            for m in (re.search(r"gd_state16_kernel<([^>]*)>", n) for n in names) if m]


def _state16_launches(names):
    """(plain, split) launch counts of gd_state16_kernel with fp32 operands."""
    kinds = _state16_kinds(names)
    return kinds.count((False, False)), kinds.count((True, False))


@pytest.mark.parametrize("B,T,H,V,strength,mode,dht_too,dtype", STATE32_CASES)
def test_split_state_passes(monkeypatch, B, T, H, V, strength, mode, dht_too, dtype):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "bf16x3")
    xs = _inputs(B, T, H, 64, V, strength, dtype, seed=B * T + 5 * V, gate_mode=mode)
    # the forward, the recomputed forward and the reverse pass on the split kernel, none on TF32
    _, names = _cuda_kernels_run(lambda: _check(dtype, *xs, dht_too=dht_too))
    assert _state16_launches(names) == (0, 3), names
    assert not any("gd_state_kernel" in n for n in names), names


def test_split_state_passes_leave_bf16_inputs_alone(monkeypatch):
    """GD_STATE32 is for fp32 / fp16 inputs: bf16 ones keep the plain bf16 passes (or TF32)
    whatever it says, bit for bit."""
    require_kernel("cuda")
    xs = _inputs(2, 200, 2, 64, 64, 1.0, torch.bfloat16, seed=91)

    def run(state32, state):
        with monkeypatch.context() as mp:
            mp.setenv("HORIZONSTREAM_GD_STATE32", state32)
            mp.setenv("HORIZONSTREAM_GD_STATE", state)
            mp.setenv("HORIZONSTREAM_GD_BWD_STATES", state)
            leaves = [x.clone().requires_grad_() for x in xs]
            o, ht = hk.chunk_gated_delta(*leaves[:5], initial_state=leaves[5], output_final_state=True)
            return (o, ht) + torch.autograd.grad(o.float().sum() + ht.sum(), leaves)

    for state, want in (("bf16", (3, 0)), ("tf32", (0, 0))):
        got, names = _cuda_kernels_run(lambda: run("bf16x3", state))
        assert _state16_launches(names) == want, (state, names)
        for a, b in zip(got, run("tf32", state)):
            assert torch.equal(a, b), state


def test_split_state_passes_varlen_auto_and_where_they_apply(monkeypatch):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "bf16x3")
    cu, xs = _packed(71, dtype=torch.float32)
    _check(torch.float32, *xs, cu=cu)
    _check(torch.float32, *xs, cu=cu, with_state=False, dht_too=False)

    def run(choice, inputs, cu=None, **env):
        return _outputs_and_grads(monkeypatch, inputs, cu, {"HORIZONSTREAM_GD_STATE32": choice, **env})

    # all three passes took the split kernel (the forward, the recomputed forward, the reverse),
    # and TF32 none of them
    split, names = _cuda_kernels_run(lambda: run("bf16x3", xs, cu))
    assert _state16_launches(names) == (0, 3), names
    assert not any("gd_state_kernel" in n for n in names), names
    tf32, names = _cuda_kernels_run(lambda: run("tf32", xs, cu))
    assert _state16_launches(names) == (0, 0), names
    # against the 3xTF32 passes: the same function up to the split products' rounding (dg
    # against the size of its terms, as in _check); and they did differ
    for i, (a, b) in enumerate(zip(split, tf32)):
        if i == 5:
            ref = (xs[0].float() * tf32[2].float()).norm() + (xs[1].float() * tf32[3].float()).norm()
            assert float((a.float() - b.float()).norm() / ref) < 1e-4
        else:
            assert rel_err(a, b) < 1e-4, i
    assert not torch.equal(split[0], tf32[0])
    # copy stages and the one-stream backward change nothing, bit for bit
    for env in ({"HORIZONSTREAM_GD_STATE16_STAGES": "4"}, {"HORIZONSTREAM_GD_BWD_STREAMS": "1"}):
        for a, b in zip(run("bf16x3", xs, cu, **env), split):
            assert torch.equal(a, b), env
    # inputs it does not cover take the TF32 passes, bit for bit: K = 128, V not a multiple of 16
    for inputs in (_packed(72, dtype=torch.float32, K=128, V=64)[1], _packed(73, dtype=torch.float32, K=64, V=40)[1]):
        for a, b in zip(run("bf16x3", inputs, cu), run("tf32", inputs, cu)):
            assert torch.equal(a, b)
    # auto: split where the (sequence, head) pairs are at most half the SMs, TF32 beyond
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    narrow = _inputs(1, 130, 2, 64, 32, 1.0, torch.float32, seed=74)
    wide = _inputs(1, 130, sms, 64, 32, 1.0, torch.float32, seed=75)
    for a, b in zip(run("auto", narrow), run("bf16x3", narrow)):
        assert torch.equal(a, b)
    for a, b in zip(run("auto", wide), run("tf32", wide)):
        assert torch.equal(a, b)
    # the default (unset) is auto since run 23
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "")
    default = hk.chunk_gated_delta(*narrow[:5], initial_state=narrow[5], output_final_state=True)
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "auto")
    forced = hk.chunk_gated_delta(*narrow[:5], initial_state=narrow[5], output_final_state=True)
    assert torch.equal(default[0], forced[0]) and torch.equal(default[1], forced[1])
    # a bad value raises for every dtype and shape, forward and backward, whether it applies or not
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "fast")
    wide_k = _inputs(1, 70, 2, 128, 64, 1.0, torch.float32, seed=76)
    for inputs in (narrow, wide_k, [x.bfloat16() if i < 3 else x for i, x in enumerate(narrow)]):  # bf16 q, k, v
        with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_STATE32 must be auto, tf32 or bf16x3, got 'fast'"):
            hk.chunk_gated_delta(*inputs[:5])
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "")
    leaves = [x.clone().requires_grad_() for x in narrow[:5]]
    o, _ = hk.chunk_gated_delta(*leaves)
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "fast")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_STATE32 must be auto, tf32 or bf16x3, got 'fast'"):
        o.float().sum().backward()


# HORIZONSTREAM_GD_W16=on (opt-in; run 23: no fwd+bwd gain): W and kdec written in bf16 by gd_prep16 and
# copied as they are by the bf16 state passes, instead of fp32 rounded to bf16 by those passes:
# the same roundings, so the output, final state and every gradient bit for bit those of
# "off", on walks shorter than the copy stages, a long one, a packed batch with an empty
# sequence, at 2, 3 and 4 stages, on one and two streams, through the fused-prepare forward;
# shown by the profiler to have run (and not where it does not apply).
def test_bf16_w_and_kdec_change_nothing(monkeypatch):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "bf16")
    monkeypatch.setenv("HORIZONSTREAM_GD_BWD_STATES", "bf16")
    cu, packed = _packed(81)
    cases = [(_inputs(1, 40, 2, 64, 32, 1.0, torch.bfloat16, seed=82), None),
             (_inputs(2, 100, 2, 64, 64, 1.0, torch.bfloat16, seed=83), None),
             (_inputs(1, 0, 2, 64, 64, 1.0, torch.bfloat16, seed=87), None),  # no chunks: finish = start
             (_inputs(1, 1500, 3, 64, 48, 0.3, torch.bfloat16, seed=84), None),
             (_inputs(2, 300, 2, 64, 64, 0.5, torch.bfloat16, seed=85, gate_mode="resets"), None),
             (packed, cu)]

    def run(w16, inputs, cu, **env):
        return _outputs_and_grads(monkeypatch, inputs, cu, {"HORIZONSTREAM_GD_W16": w16, **env})

    for inputs, cu_in in cases:
        off = run("off", inputs, cu_in)
        for env in ({}, {"HORIZONSTREAM_GD_STATE16_STAGES": "3"}, {"HORIZONSTREAM_GD_STATE16_STAGES": "4"},
                    {"HORIZONSTREAM_GD_BWD_STREAMS": "1"}):
            for a, b in zip(run("on", inputs, cu_in, **env), off):
                assert torch.equal(a, b), env
    # it ran: the forward, the recomputed forward and the reverse pass on bf16 W and kdec
    _, names = _cuda_kernels_run(lambda: run("on", *cases[1]))
    assert _state16_kinds(names) == [(False, True)] * 3, names
    _, names = _cuda_kernels_run(lambda: run("off", *cases[1]))
    assert _state16_kinds(names) == [(False, False)] * 3, names
    # the fused-prepare forward (no gradients) with the in-op norm and gate
    raw = _raw_gate_inputs(1, 700, 2, 64, 64, torch.bfloat16, torch.bfloat16, seed=86)

    def fused(w16):
        monkeypatch.setenv("HORIZONSTREAM_GD_W16", w16)
        return _release_forward(raw)

    (o1, h1), names = _cuda_kernels_run(lambda: fused("on"))
    assert _state16_kinds(names) == [(False, True)], names
    o0, h0_ = fused("off")
    assert torch.equal(o1, o0) and torch.equal(h1, h0_)
    # where it does not apply, nothing changes and the fp32 scratch is used: the TF32 state
    # passes, the fp64-gate transform (fp32 W from that kernel), fp16 inputs
    xs = cases[1][0]
    for env in ({"HORIZONSTREAM_GD_STATE": "tf32", "HORIZONSTREAM_GD_BWD_STATES": "tf32"},
                {"HORIZONSTREAM_GD_PREP": "fp64"}):
        got, names = _cuda_kernels_run(lambda: run("on", xs, None, **env))
        assert not any(w16 for _, w16 in _state16_kinds(names)), (env, names)
        for a, b in zip(got, run("off", xs, None, **env)):
            assert torch.equal(a, b), env
    half = [x.half() if x.dtype == torch.bfloat16 else x for x in xs]
    for a, b in zip(run("on", half, None), run("off", half, None)):
        assert torch.equal(a, b)
    # a final-state gradient the reverse pass cannot read with 8-byte accesses (4-byte aligned):
    # the backward keeps fp32 W and kdec for its TF32 reverse pass, with the same gradients
    q, k, v, g, beta, h0 = xs
    do = torch.randn_like(v)
    n = h0.numel()
    dht = torch.randn(n + 1, device="cuda")[1:].view(h0.shape)
    assert dht.data_ptr() % 8 != 0
    bwd = torch.ops.horizonstream.chunk_gated_delta_bwd
    monkeypatch.setenv("HORIZONSTREAM_GD_W16", "on")
    got, names = _cuda_kernels_run(lambda: bwd(q, k, v, g.float(), beta.float(), do, dht, 0.125, h0, None))
    assert not any(w16 for _, w16 in _state16_kinds(names)), names
    monkeypatch.setenv("HORIZONSTREAM_GD_W16", "off")
    for a, b in zip(got, bwd(q, k, v, g.float(), beta.float(), do, dht, 0.125, h0, None)):
        assert torch.equal(a, b)
    monkeypatch.setenv("HORIZONSTREAM_GD_W16", "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_W16 must be off or on, got 'yes'"):
        hk.chunk_gated_delta(*xs[:5])


# HORIZONSTREAM_GD_FUSED_OUTPUT=on: the forward state pass computes O itself from bf16 qe and
# A (gated_delta_state16.cuh, kOut), so gd_output_kernel does not run. The recurrence is W16's,
# so the final state is bit for bit the default's; O is rounded differently (bf16 operands) and
# is checked, with every gradient (the backward recomputes as before), against the fp64
# recurrence: walks shorter than the copy stages, a long one with h0, resets, a packed batch
# with an empty sequence (rows past a chunk's end belong to the next sequence), V = 32 and 48
# (several column blocks), 2 to 4 stages, the fused-prepare forward with the in-op norm and
# gate. HORIZONSTREAM_GD_OVERLAP=on (the walk beside the transform, on flags) gives the fused
# values bit for bit, also at the release's 64 blocks. Where it does not apply nothing
# changes; bad values raise.
def test_fused_output_forward(monkeypatch):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "bf16")
    cu, packed = _packed(91)
    cases = [(_inputs(1, 40, 2, 64, 32, 1.0, torch.bfloat16, seed=92), None),
             (_inputs(2, 100, 2, 64, 64, 1.0, torch.bfloat16, seed=93), None),
             (_inputs(1, 1500, 3, 64, 48, 0.3, torch.bfloat16, seed=94), None),
             (_inputs(2, 300, 2, 64, 64, 0.5, torch.bfloat16, seed=95, gate_mode="resets"), None),
             (packed, cu)]

    def forward(fused, xs, cu_in, **env):
        with monkeypatch.context() as mp:
            mp.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", fused)
            for key, val in env.items():
                mp.setenv(key, val)
            poison_cuda_cache("cuda")
            with torch.no_grad():
                return hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True, cu_seqlens=cu_in)

    for xs, cu_in in cases:
        o0, h0_ = forward("off", xs, cu_in)
        o_f, _ = forward("on", xs, cu_in)
        for env in ({}, {"HORIZONSTREAM_GD_STATE16_STAGES": "3"}, {"HORIZONSTREAM_GD_STATE16_STAGES": "4"},
                    {"HORIZONSTREAM_GD_W16": "on"}, {"HORIZONSTREAM_GD_OVERLAP": "on"},
                    {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_STATE16_STAGES": "3"},
                    {"HORIZONSTREAM_GD_OVERLAP": "serial"}):
            (o1, h1), names = _cuda_kernels_run(lambda: forward("on", xs, cu_in, **env))
            assert _state16_fused_outputs(names) == [True], (env, names)
            assert not any("gd_output_kernel" in n for n in names), names
            # the overlapped walk allocates its flags (a byte fill) and changes no value
            assert any("FillFunctor<unsigned char>" in n for n in names) == ("HORIZONSTREAM_GD_OVERLAP" in env), names
            assert torch.equal(h1, h0_) and torch.equal(o1, o_f), env
            assert o1.dtype == o0.dtype and o1.shape == o0.shape
            assert rel_err(o1, o0) < 1e-2, (env, rel_err(o1, o0))
        # against the fp64 recurrence, and the gradients through the autograd forward
        with monkeypatch.context() as mp:
            mp.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "on")
            _check(torch.bfloat16, *xs, cu=cu_in)
    # T = 0: no chunks, the final state is the initial one
    empty = _inputs(1, 0, 2, 64, 64, 1.0, torch.bfloat16, seed=96)
    o1, h1 = forward("on", empty, None)
    assert o1.shape == (1, 0, 2, 64) and torch.equal(h1, empty[5].float())
    # the fused-prepare forward (the release's call) with the in-op norm and gate
    raw = _raw_gate_inputs(1, 700, 2, 64, 64, torch.bfloat16, torch.bfloat16, seed=97)

    def release(fused):
        monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", fused)
        return _release_forward(raw)

    (o1, h1), names = _cuda_kernels_run(lambda: release("on"))
    assert _state16_fused_outputs(names) == [True] and not any("gd_output_kernel" in n for n in names), names
    o0, h0_ = release("off")
    assert torch.equal(h1, h0_) and rel_err(o1, o0) < 1e-2
    # where it does not apply (the TF32 state pass, the fp64-gate transform, fp16 inputs, K = 128)
    # the outputs are the default's bit for bit
    xs = cases[1][0]
    for env in ({"HORIZONSTREAM_GD_STATE": "tf32"}, {"HORIZONSTREAM_GD_PREP": "fp64"}):
        (o1, h1), names = _cuda_kernels_run(lambda: forward("on", xs, None, **env))
        assert not any(_state16_fused_outputs(names)), (env, names)
        o0, h0_ = forward("off", xs, None, **env)
        assert torch.equal(o1, o0) and torch.equal(h1, h0_), env
    for other in ([x.half() if x.dtype == torch.bfloat16 else x for x in xs],
                  _inputs(1, 100, 2, 128, 64, 1.0, torch.bfloat16, seed=98)):
        for a, b in zip(forward("on", other, None), forward("off", other, None)):
            assert torch.equal(a, b)
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_FUSED_OUTPUT must be on or off, got 'yes'"):
        hk.chunk_gated_delta(*xs[:5])


# The overlapped walk at the release's head count and column blocks (16 × 4 = 64 blocks, fewer
# than the SMs of an H100 / H200), through the fused-prepare forward, repeated, at both
# shared-memory carveouts (HORIZONSTREAM_GD_CARVEOUT, which moves blocks between SMs): the fused
# values every time, bit for bit (no race on the flags); bad values raise.
def test_overlapped_walk_at_the_release_width(monkeypatch, tmp_path):
    require_kernel("cuda")
    if torch.cuda.get_device_properties(0).multi_processor_count <= 64:
        # the op overlaps only where the walk's blocks are fewer than the SMs: here it never does
        pytest.skip("this GPU has at most 64 SMs, so the op never overlaps a 64-block walk")
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "on")
    raw = _raw_gate_inputs(1, 5000, 16, 64, 64, torch.bfloat16, torch.bfloat16, seed=99)

    def release():
        return _release_forward(raw)

    o1, h1 = release()
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
    for carveout in ("max", "driver", "max", "", "driver"):
        monkeypatch.setenv("HORIZONSTREAM_GD_CARVEOUT", carveout)
        poison_cuda_cache("cuda")
        (o2, h2), names = _cuda_kernels_run(release)
        assert any("FillFunctor<unsigned char>" in n for n in names), (carveout, names)
        assert torch.equal(o2, o1) and torch.equal(h2, h1), carveout
    monkeypatch.setenv("HORIZONSTREAM_GD_CARVEOUT", "most")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_CARVEOUT must be max or driver, got 'most'"):
        release()
    monkeypatch.delenv("HORIZONSTREAM_GD_CARVEOUT")
    # the diagnostic serial form (the overlap's transform, then the walk) and the trace
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "serial")
    o2, h2 = release()
    assert torch.equal(o2, o1) and torch.equal(h2, h1)
    def traced_release(name):
        """release() under HORIZONSTREAM_GD_TRACE: its values (checked to be o1, h1's) and trace."""
        path = tmp_path / f"trace_{name}.bin"
        monkeypatch.setenv("HORIZONSTREAM_GD_TRACE", str(path))
        o2, h2 = release()
        monkeypatch.delenv("HORIZONSTREAM_GD_TRACE")
        assert torch.equal(o2, o1) and torch.equal(h2, h1), name
        return gd_trace.read_trace(path)

    chunks = -(-5000 // 64)
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    for mode in ("on", "serial", "off"):
        monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", mode)
        trace = traced_release(mode)
        assert trace.overlapped == (mode == "on") and trace.prep.shape == (chunks * 16, 8), mode
        assert trace.walk.shape == (16 * 4, 4)
        _check_walk_steps(trace, chunks)
        for rec in (trace.prep, trace.walk):
            # (SM ids need not be contiguous: only their count is bounded)
            assert len(set(rec[:, 0].tolist())) <= sms and (rec[:, 2] > rec[:, 1]).all() and (rec[:, 1] > 0).all()
        assert (trace.prep[:, 3:] > 0).all() and trace.prep_tiled.all(), mode  # (auto: tiled in gd_prep16)
        if mode == "on":  # side by side: the walk starts before the transform's last block ends
            assert trace.walk[:, 1].min() < trace.prep[:, 2].max()
        else:  # one after the other: the walk starts after the last transform block ends
            assert trace.walk[:, 1].min() >= trace.prep[:, 2].max(), mode
    # the solve's knob reaches the transform (and a bad value raises before the overlapped
    # walk is launched: the calls after it run)
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
    for choice in ("rows", "tiled"):
        monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", choice)
        assert (traced_release(choice).prep_tiled == (choice == "tiled")).all(), choice
    monkeypatch.delenv("HORIZONSTREAM_GD_SOLVE")
    for var, bad in (("HORIZONSTREAM_GD_SOLVE", "blocks"), ("HORIZONSTREAM_GD_CARVEOUT", "most")):
        monkeypatch.setenv(var, bad)
        with pytest.raises(RuntimeError, match=f"{var} must be"):
            release()
        monkeypatch.delenv(var)
        o2, h2 = release()
        assert torch.equal(o2, o1) and torch.equal(h2, h1)
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "maybe")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_OVERLAP must be on, off, force or serial, got 'maybe'"):
        release()


# HORIZONSTREAM_GD_WALK_COLUMNS=32: the fused bf16 forward walk with two groups of 16 columns per
# block (256 threads sharing one stage of the chunk's tiles). Every column's arithmetic is the
# 16-column block's, so outputs, final states and (through the forward that keeps its scratch)
# gradients are the same bit for bit, alone, beside the transform, after it, at 3 and 4 stages;
# V not a multiple of 32 keeps 16-column blocks; at the release width the overlapped walk has 32
# blocks and is traced; a bad value raises.
def test_walk_columns_32_change_nothing(monkeypatch, tmp_path):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE", "bf16")
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "on")
    cu, packed = _packed(301)
    cases = [(_inputs(1, 40, 2, 64, 32, 1.0, torch.bfloat16, seed=302), None, 2),
             (_inputs(2, 300, 2, 64, 64, 0.5, torch.bfloat16, seed=303, gate_mode="resets"), None, 2),
             (_inputs(1, 1500, 3, 64, 96, 0.3, torch.bfloat16, seed=304), None, 2),
             (_inputs(1, 200, 2, 64, 48, 1.0, torch.bfloat16, seed=305), None, 1),  # (V = 48: 16 columns)
             (packed, cu, 2)]

    def forward(columns, xs, cu_in, **env):
        return _forward_with(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_WALK_COLUMNS": columns, **env})

    for xs, cu_in, groups in cases:
        ref, names = _cuda_kernels_run(lambda: forward("16", xs, cu_in))
        assert _state16_groups(names) == [1], names
        for env in ({}, {"HORIZONSTREAM_GD_OVERLAP": "on"}, {"HORIZONSTREAM_GD_OVERLAP": "serial"},
                    {"HORIZONSTREAM_GD_STATE16_STAGES": "3"},
                    {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_STATE16_STAGES": "4"}):
            got, names = _cuda_kernels_run(lambda: forward("32", xs, cu_in, **env))
            assert _state16_groups(names) == [groups], (env, names)
            assert all(torch.equal(a, b) for a, b in zip(got, ref)), env
        # with gradients: the forward that keeps its scratch for the backward (saved states, new_v
        # written back; for the pack, whose sequences average under 512 tokens, the recomputing
        # pair, whose forward is the fused walk too under GD_FUSED_OUTPUT=on, as run 47 showed)
        saving = {"HORIZONSTREAM_GD_SAVE_SCRATCH": "on"}
        with_16 = _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_WALK_COLUMNS": "16", **saving})
        with_32, names = _cuda_kernels_run(lambda: _outputs_and_grads(
            monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_WALK_COLUMNS": "32", **saving}))
        assert (2 in _state16_groups(names)) == (groups == 2), names
        for a, b in zip(with_32, with_16):
            assert torch.equal(a, b)
    # the release width: 16 heads × 2 column blocks, beside the transform on its flags, traced
    if torch.cuda.get_device_properties(0).multi_processor_count > 32:
        raw = _raw_gate_inputs(1, 3000, 16, 64, 64, torch.bfloat16, torch.bfloat16, seed=306)
        monkeypatch.setenv("HORIZONSTREAM_GD_WALK_COLUMNS", "16")
        o16, h16 = _release_forward(raw)
        monkeypatch.setenv("HORIZONSTREAM_GD_WALK_COLUMNS", "32")
        chunks = -(-3000 // 64)
        for mode in ("on", "serial", "off"):
            monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", mode)
            path = tmp_path / f"trace32_{mode}.bin"
            monkeypatch.setenv("HORIZONSTREAM_GD_TRACE", str(path))
            (o32, h32), names = _cuda_kernels_run(lambda: _release_forward(raw))
            monkeypatch.delenv("HORIZONSTREAM_GD_TRACE")
            assert torch.equal(o32, o16) and torch.equal(h32, h16), mode
            assert _state16_groups(names) == [2], names
            trace = gd_trace.read_trace(path)
            assert trace.overlapped == (mode == "on") and trace.walk.shape == (16 * 2, 4), mode
            _check_walk_steps(trace, chunks)
        monkeypatch.delenv("HORIZONSTREAM_GD_OVERLAP")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_WALK_COLUMNS must be 16 or 32, got '64'"):
        forward("64", cases[1][0], None)


def _check_walk_steps(trace, chunks, heads=16):
    """The walk's step samples (the timer at its steps 0, 16, …): one per 16 chunks, increasing,
    after the block's start, zero past the walk's steps; and summarize's lag along the sequence."""
    n = (chunks - 1) // 16 + 1
    steps = trace.walk_steps
    assert steps.shape == (trace.walk.shape[0], gd_trace.WALK_STEP_SAMPLES), steps.shape
    assert (steps[:, :n] > 0).all() and (steps[:, n:] == 0).all()
    assert (steps[:, 0] >= trace.walk[:, 1]).all() and (steps[:, n - 1] <= trace.walk[:, 2]).all()
    assert (steps[:, 1:n] > steps[:, :n - 1]).all()
    s = gd_trace.summarize(trace, heads=heads)
    assert list(s["walk_lag_us"])[0] == 0 and list(s["walk_lag_us"])[-1] == 16 * (n - 1)


# The defaults since run 23, unpinned (the autouse fixture leaves test_the_defaults_* alone):
# bf16 inputs at few (sequence, head) pairs take the fused output and the overlapped walk (no
# output kernel; the flags' byte fill where the walk's blocks are fewer than the SMs), bit for
# bit the values of those knobs set explicitly; fp32 inputs take the compact transform and, at
# few pairs, the split state passes (2 launches, forward and reverse: the backward reads the
# forward's states), fp16
# inputs the fp64-gate transform and the split passes, each within its bounds of the fp64
# recurrence, gradients included.
def test_the_defaults_bf16(monkeypatch):
    require_kernel("cuda")
    for var in ("HORIZONSTREAM_GD_FUSED_OUTPUT", "HORIZONSTREAM_GD_OVERLAP", "HORIZONSTREAM_GD_STATE32"):
        monkeypatch.delenv(var, raising=False)
    raw = _raw_gate_inputs(1, 2000, 8, 64, 64, torch.bfloat16, torch.bfloat16, seed=101)

    def release(**env):
        with monkeypatch.context() as mp:
            for key, val in env.items():
                mp.setenv(key, val)
            return _release_forward(raw)

    (o, ht), names = _cuda_kernels_run(release)
    assert _state16_fused_outputs(names) == [True] and not any("gd_output_kernel" in n for n in names), names
    walk_blocks = 1 * 8 * 64 // 16
    overlapped = walk_blocks < torch.cuda.get_device_properties(0).multi_processor_count
    assert any("FillFunctor<unsigned char>" in n for n in names) == overlapped, names
    o1, h1 = release(HORIZONSTREAM_GD_FUSED_OUTPUT="on", HORIZONSTREAM_GD_OVERLAP="on")
    assert torch.equal(o, o1) and torch.equal(ht, h1)
    # and with gradients (the autograd forward takes the same fused walk) against fp64
    xs = _inputs(1, 300, 2, 64, 64, 1.0, torch.bfloat16, seed=102)
    _, names = _cuda_kernels_run(lambda: _check(torch.bfloat16, *xs))
    assert not any("gd_output_kernel" in n for n in names), names


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16], ids=str)
def test_the_defaults_fp32_and_fp16(monkeypatch, dtype):
    require_kernel("cuda")
    for var in ("HORIZONSTREAM_GD_FUSED_OUTPUT", "HORIZONSTREAM_GD_OVERLAP", "HORIZONSTREAM_GD_STATE32",
                "HORIZONSTREAM_GD_PREP", "HORIZONSTREAM_GD_OVERLAP32", "HORIZONSTREAM_GD_COMPACT_WU",
                "HORIZONSTREAM_GD_SPLIT_OPERANDS", "HORIZONSTREAM_GD_COMPACT_LOADS",
                "HORIZONSTREAM_GD_FUSED_PREPARE32", "HORIZONSTREAM_GD_OUTPUT32", "HORIZONSTREAM_GD_FUSED_OUTPUT32"):
        monkeypatch.delenv(var, raising=False)
    xs = _inputs(1, 300, 2, 64, 64, 1.0, dtype, seed=103)
    _, names = _cuda_kernels_run(lambda: _check(dtype, *xs))
    # the forward and the reverse pass (the backward reads the forward's states: SAVE_SCRATCH)
    assert _state16_launches(names) == (0, 2), names
    assert not any("gd_state_kernel" in n for n in names), names
    compact = any("gd_prep_compact_kernel" in n for n in names)
    assert compact == (dtype == torch.float32), names
    # fp32: the split walk beside the flagged compact transform (GD_OVERLAP32, on since run 31)
    flags = any("FillFunctor<unsigned char>" in n for n in names)
    assert flags == (dtype == torch.float32), names
    # since run 36: the split forward walk's direct operands (fp32 and fp16), the compact
    # transform's bf16x3 W and U (fp32)
    assert _state16_direct(names), names
    assert _compact_wu16_launched(names) == (dtype == torch.float32), names
    # since run 38: the compact transform's loads by cp.async (fp32), and for calls without
    # gradients the in-op norm and gate inside it (no prepare kernel; fp16 keeps the two ops)
    assert _compact_async_launched(names) == (dtype == torch.float32), names
    # since run 39: fp32's output kernel in bf16x3 (gd_output_kernel16x3), fp16's the 3xTF32 one
    assert any("gd_output_kernel16x3" in n for n in names) == (dtype == torch.float32), names
    assert any("gd_output_kernel<" in n for n in names) == (dtype != torch.float32), names
    raw = _raw_gate_inputs(1, 300, 2, 64, 64, dtype, dtype, seed=106)
    _, names = _cuda_kernels_run(lambda: _release_forward(raw))
    assert any("prepare_kernel" in n for n in names) == (dtype != torch.float32), names
    assert _compact_async_launched(names) == (dtype == torch.float32), names
    cu, packed = _packed(104, dtype=dtype)
    _check(dtype, *packed, cu=cu)
    _check(dtype, *_inputs(2, 300, 2, 64, 64, 0.5, dtype, seed=105, gate_mode="resets"))


# HORIZONSTREAM_GD_FUSED_PREPARE=on: calls that need no gradient take
# chunk_gated_delta_prepared_fwd, whose bf16 transform does the in-op L2 norm and gate itself
# with gated_delta_prepare's arithmetic: the output and final state bit for bit those of the
# two ops, for each combination of norm and gate, a bf16 and an fp32 raw gate, no dt_bias,
# a packed batch with initial states, T off the chunk grid; inputs the bf16 kernel does not
# cover take the two ops inside the same op (fp16, K = 128) or the compact transform's own
# in-op preparation (fp32 with an fp32 gate, GD_FUSED_PREPARE32), again bit for bit. Calls
# that need gradients keep the autograd path; a bad value raises.
def _raw_gate_inputs(B, T, H, K, V, dtype, g_dtype, seed, n_states=None):
    gen = torch.Generator(device="cuda").manual_seed(seed)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    q, k, v = r(B, T, H, K).to(dtype), r(B, T, H, K).to(dtype), r(B, T, H, V).to(dtype)
    graw = r(B, T, H, K).to(g_dtype)
    beta = torch.rand(B, T, H, device="cuda", generator=gen)
    A_log = torch.empty(H, device="cuda").uniform_(1, 16, generator=gen).log()
    dt = torch.exp(torch.empty(H * K, device="cuda").uniform_(0, 1, generator=gen) * 4.6 - 6.9)
    dt_bias = dt + torch.log(-torch.expm1(-dt))
    h0 = r(n_states or B, H, K, V) * 0.5
    return q, k, v, graw, beta, A_log, dt_bias, h0


@pytest.mark.parametrize("l2norm,gate,dt_too,g_dtype", [
    (True, True, True, torch.bfloat16),   # the release's flags
    (True, True, True, torch.float32),
    (True, True, False, torch.bfloat16),
    (False, True, True, torch.bfloat16),
    (True, False, False, torch.bfloat16),  # g is then the log decay itself
])
def test_fused_prepare_forward_is_the_two_op_forward(monkeypatch, l2norm, gate, dt_too, g_dtype):
    require_kernel("cuda")
    lens = [70, 0, 1, 128, 63, 200]
    cu = torch.tensor([0] + list(torch.tensor(lens).cumsum(0)), device="cuda")
    dense = _raw_gate_inputs(2, 333, 3, 64, 64, torch.bfloat16, g_dtype, seed=61)
    packed = _raw_gate_inputs(1, sum(lens), 2, 64, 48, torch.bfloat16, g_dtype, seed=62, n_states=len(lens))
    others = [_raw_gate_inputs(1, 150, 2, 64, 64, torch.float16, g_dtype, seed=63),
              _raw_gate_inputs(1, 150, 2, 64, 64, torch.float32, torch.float32, seed=64),
              _raw_gate_inputs(1, 150, 2, 128, 64, torch.bfloat16, g_dtype, seed=65)]

    def run(choice, xs, cu=None):
        q, k, v, graw, beta, A_log, dt_bias, h0 = xs
        if not l2norm:
            # without the in-op norm the caller gives unit rows (as the model does): raw
            # N(0, 1) rows of K = 64 have |k|^2 ~ 64, so beta |k|^2 > 2 and the delta rule
            # diverges to inf / NaN, which no equality test can then compare (NaN != NaN)
            q, k = (F.normalize(x.float(), dim=-1).to(x.dtype) for x in (q, k))
        g = graw if gate else -F.softplus(graw.float()).to(g_dtype)  # without the gate: a log decay
        monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_PREPARE", choice)
        poison_cuda_cache("cuda")
        with torch.no_grad():
            return hk.chunk_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True,
                                        use_qk_l2norm_in_kernel=l2norm, A_log=A_log if gate else None,
                                        dt_bias=dt_bias if gate and dt_too else None, cu_seqlens=cu)

    for xs, cu_in in [(dense, None), (packed, cu)] + [(x, None) for x in others]:
        a, b = run("on", xs, cu_in), run("off", xs, cu_in)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
        assert torch.isfinite(a[0]).all()

    def kernels(choice, xs, cu=None):
        return _cuda_kernels_run(lambda: run(choice, xs, cu))[1]

    # the comparison above was fused against two ops: with "on" the transform took the raw
    # inputs (its prepared instantiation, and no prepare kernel), with "off" the two ops ran;
    # inputs the fused kernel does not cover (here: the fp64-gate transform forced) keep the
    # prepare kernel under "on" too
    for xs, cu_in in ((dense, None), (packed, cu)):
        on, off = kernels("on", xs, cu_in), kernels("off", xs, cu_in)
        assert kernels("", xs, cu_in) == on  # unset: the default, on
        # (kPrepared: gd_prep16_kernel's second template argument)
        assert True in _prep16_prepared(on) and not any("prepare_kernel" in n for n in on), on
        assert any("prepare_kernel" in n for n in off) and True not in _prep16_prepared(off), off
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", "fp64")
    forced = kernels("on", dense)
    assert any("prepare_kernel" in n for n in forced) and not any("gd_prep16" in n for n in forced), forced
    monkeypatch.delenv("HORIZONSTREAM_GD_PREP")
    # the op's fake kernel and schema
    q, k, v, graw, beta, A_log, dt_bias, h0 = dense
    torch.library.opcheck(torch.ops.horizonstream.chunk_gated_delta_prepared_fwd,
                          (q, k, v, graw, beta, A_log if gate else None, dt_bias if gate and dt_too else None,
                           0.125, h0, None, l2norm, gate),
                          test_utils=("test_schema", "test_faketensor"))
    # gradients: the autograd path, whatever the knob
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_PREPARE", "on")
    leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    o, _ = hk.chunk_gated_delta(*leaves, graw, beta, use_qk_l2norm_in_kernel=l2norm,
                                A_log=A_log if gate else None, dt_bias=dt_bias if gate and dt_too else None)
    assert all(gr is not None for gr in torch.autograd.grad(o.float().sum(), leaves))
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_PREPARE", "yes")
    with pytest.raises(ValueError, match="HORIZONSTREAM_GD_FUSED_PREPARE must be on or off, got 'yes'"):
        with torch.no_grad():
            hk.chunk_gated_delta(q, k, v, graw, beta, use_qk_l2norm_in_kernel=True, A_log=A_log)


# HORIZONSTREAM_GD_FUSED_PREPARE32=on (the default since run 38): for fp32 inputs with K = 64 and
# an fp32 gate, the in-op norm and gate inside the compact transform: the output and final state bit for bit the
# two ops' (each combination of norm and gate, a packed batch with initial states, T off the
# chunk grid, the release width, also beside the overlapped split walk of GD_OVERLAP32), with
# no prepare kernel; inputs it does not cover (a bf16 gate, K = 128, fp16) keep the two ops; a
# bad value raises.
@pytest.mark.parametrize("l2norm,gate,dt_too", [(True, True, True), (True, True, False), (False, True, True),
                                                (True, False, False)])
def test_fused_prepare32_is_the_two_op_forward(monkeypatch, l2norm, gate, dt_too):
    require_kernel("cuda")
    monkeypatch.delenv("HORIZONSTREAM_GD_STATE32", raising=False)
    lens = [70, 0, 1, 128, 63, 200]
    cu = torch.tensor([0] + list(torch.tensor(lens).cumsum(0)), device="cuda")
    f32 = torch.float32
    dense = _raw_gate_inputs(2, 333, 3, 64, 64, f32, f32, seed=271)
    packed = _raw_gate_inputs(1, sum(lens), 2, 64, 48, f32, f32, seed=272, n_states=len(lens))
    wide = _raw_gate_inputs(1, 3000, 16, 64, 64, f32, f32, seed=273)

    def run(choice, xs, cu=None, **env):
        q, k, v, graw, beta, A_log, dt_bias, h0 = xs
        if not l2norm:  # unit rows, as in test_fused_prepare_forward_is_the_two_op_forward
            q, k = (F.normalize(x.float(), dim=-1).to(x.dtype) for x in (q, k))
        g = graw if gate else -F.softplus(graw.float()).to(graw.dtype)
        with monkeypatch.context() as mp:
            for key, val in {"HORIZONSTREAM_GD_FUSED_PREPARE32": choice, **env}.items():
                mp.setenv(key, val)
            poison_cuda_cache("cuda")
            with torch.no_grad():
                return hk.chunk_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True,
                                            use_qk_l2norm_in_kernel=l2norm, A_log=A_log if gate else None,
                                            dt_bias=dt_bias if gate and dt_too else None, cu_seqlens=cu)

    for xs, cu_in in ((dense, None), (packed, cu), (wide, None)):
        for env in ({}, {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_OVERLAP32": "on"},
                    {"HORIZONSTREAM_GD_COMPACT_WU": "tf32x3"},
                    {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_OVERLAP32": "on",
                     "HORIZONSTREAM_GD_COMPACT_WU": "tf32x3"},
                    {"HORIZONSTREAM_GD_COMPACT_LOADS": "sync"},
                    {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_OVERLAP32": "on",
                     "HORIZONSTREAM_GD_COMPACT_LOADS": "sync"}):
            off = run("off", xs, cu_in, **env)
            on, names = _cuda_kernels_run(lambda: run("on", xs, cu_in, **env))
            assert torch.equal(on[0], off[0]) and torch.equal(on[1], off[1]), env
            assert torch.isfinite(on[0]).all()
            assert not any("prepare_kernel" in n for n in names), names
            assert any("gd_prep_compact_kernel" in n for n in names), names
    others = [_raw_gate_inputs(1, 150, 2, 64, 64, f32, torch.bfloat16, seed=274),
              _raw_gate_inputs(1, 150, 2, 128, 64, f32, f32, seed=275),
              _raw_gate_inputs(1, 150, 2, 64, 64, torch.float16, torch.float16, seed=276)]
    for xs in others:
        off = run("off", xs)
        on, names = _cuda_kernels_run(lambda: run("on", xs))
        assert torch.equal(on[0], off[0]) and torch.equal(on[1], off[1])
        assert any("prepare_kernel" in n for n in names), names
    q, k, v, graw, beta, A_log, dt_bias, h0 = dense
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_PREPARE32", "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_FUSED_PREPARE32 must be on or off, got 'yes'"):
        with torch.no_grad():
            hk.chunk_gated_delta(q, k, v, graw, beta, use_qk_l2norm_in_kernel=True, A_log=A_log)


def test_matches_cpu_kernel():
    require_kernel("cuda")
    xs = _inputs(2, 190, 2, 64, 64, 2.0, torch.float32, seed=21)
    o, ht = hk.chunk_gated_delta(*xs[:5], initial_state=xs[5], output_final_state=True)
    co, cht = hk.chunk_gated_delta(*(x.cpu() for x in xs[:5]), initial_state=xs[5].cpu(),
                                   output_final_state=True)
    assert rel_err(o.cpu(), co) < 1e-4 and rel_err(ht.cpu(), cht) < 1e-4


def test_nan_stays_in_its_sequence():
    require_kernel("cuda")
    cu = torch.tensor([0, 100, 200], device="cuda")  # two sequences of 100 tokens
    q, k, v, g, beta, h0 = _inputs(1, 200, 2, 64, 64, 1.0, torch.float32, seed=2, n_states=2)
    v[0, 30, 1, 5] = float("nan")
    o, ht = hk.chunk_gated_delta(q, k, v, g, beta, initial_state=h0, output_final_state=True,
                                 cu_seqlens=cu)
    assert torch.isfinite(o[:, :, 0]).all() and torch.isfinite(o[:, 100:]).all()
    # (the NaN may poison its whole 64-token chunk of head 1 and everything after it there)
    assert not torch.isfinite(ht[0, 1]).all() and torch.isfinite(ht[1]).all()


def test_deterministic_backward():
    require_kernel("cuda")
    xs = _inputs(2, 300, 2, 64, 64, 1.0, torch.bfloat16, seed=4)
    results = []
    for _ in range(2):
        leaves = [x.clone().requires_grad_() for x in xs]
        o, ht = hk.chunk_gated_delta(*leaves[:5], initial_state=leaves[5], output_final_state=True)
        results.append(torch.autograd.grad(o.float().sum() + ht.sum(), leaves))
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_rejects_fp64_on_cuda():
    require_kernel("cuda")
    xs = [x.double() for x in _inputs(1, 10, 1, 64, 64, 1.0, torch.float32, seed=0)]
    with pytest.raises(RuntimeError, match="float32, float16 or bfloat16"):
        torch.ops.horizonstream.chunk_gated_delta_fwd(*xs[:5], 0.125, xs[5], None)


def test_opcheck():
    require_kernel("cuda")
    q, k, v, g, beta, h0 = _inputs(1, 70, 2, 64, 64, 1.0, torch.float32, seed=8)
    args = [x.requires_grad_() for x in (q, k, v, g, beta)]
    torch.library.opcheck(torch.ops.horizonstream.chunk_gated_delta_fwd,
                          (*args, 0.125, h0.requires_grad_(), None),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    do = torch.randn_like(v)
    torch.library.opcheck(torch.ops.horizonstream.chunk_gated_delta_bwd,
                          (q.detach(), k.detach(), v.detach(), g.detach(), beta.detach(), do, None,
                           0.125, h0.detach(), None),
                          test_utils=("test_schema", "test_faketensor"))


# HORIZONSTREAM_GD_SAVE_SCRATCH=on (the default since run 29): a call that needs gradients runs
# chunk_gated_delta_fwd_saving, whose backward (chunk_gated_delta_bwd_saved) reads the forward's
# fp32 scratch instead of recomputing the UT transform and the forward walk. The forward's passes
# are the forward op's, and the saved values are those the recomputation makes (the same kernels
# on the same inputs; the fused walk's bf16 W rounded as the plain walk rounds fp32 W), so the
# output, the final state and every gradient are the recomputing pair's bit for bit: for each
# transform (bf16, compact fp32, fp64-gate at K = 128 and for fp16) and state pass (bf16 plain,
# fused, overlapped; TF32; split), dense with T off the chunk grid and packed with an empty
# sequence; and the transform runs once per forward + backward (twice for packs of short
# sequences, which keep the recomputing pair).
SAVE = "HORIZONSTREAM_GD_SAVE_SCRATCH"
SAVING_CASES = [
    # (dtype, env, B, T, H, K, V, strength, gate_mode)
    (torch.bfloat16, {}, 1, 300, 2, 64, 64, 1.0, "plain"),  # the fused, overlapped walk
    (torch.bfloat16, {}, 1, 3000, 16, 64, 64, 0.3, "plain"),  # the release's width
    (torch.bfloat16, {"HORIZONSTREAM_GD_OVERLAP": "off"}, 2, 300, 2, 64, 32, 0.5, "resets"),
    (torch.bfloat16, {"HORIZONSTREAM_GD_FUSED_OUTPUT": "off"}, 2, 200, 3, 64, 64, 1.0, "plain"),
    (torch.bfloat16, {"HORIZONSTREAM_GD_STATE": "tf32", "HORIZONSTREAM_GD_BWD_STATES": "tf32"}, 2, 130, 2, 64, 48,
     8.0, "plain"),
    (torch.bfloat16, {}, 1, 150, 2, 128, 64, 1.5, "plain"),
    (torch.float32, {}, 2, 300, 2, 64, 64, 1.0, "plain"),
    (torch.float32, {"HORIZONSTREAM_GD_STATE32": "tf32"}, 1, 200, 2, 64, 64, 0.5, "resets"),
    (torch.float16, {}, 2, 100, 2, 64, 64, 1.0, "plain"),
]


@pytest.mark.parametrize("case", range(len(SAVING_CASES)))
def test_saving_backward_is_the_recomputing_backward(monkeypatch, case):
    require_kernel("cuda")
    for var in ("HORIZONSTREAM_GD_FUSED_OUTPUT", "HORIZONSTREAM_GD_OVERLAP", "HORIZONSTREAM_GD_STATE32"):
        monkeypatch.delenv(var, raising=False)
    dtype, env, B, T, H, K, V, strength, mode = SAVING_CASES[case]
    xs = _inputs(B, T, H, K, V, strength, dtype, seed=200 + case, gate_mode=mode)
    # a pack of long sequences (≥ 512 tokens each on average: the saving pair) and PACKED_LENS
    # (shorter: the recomputing pair, whose scratch the row bound would oversize)
    cu_long, long_pack = _packed(220 + case, dtype=dtype, K=K, V=V, lens=LONG_PACKED_LENS, strength=strength)
    cu, packed = _packed(210 + case, dtype=dtype, K=K, V=V)
    for inputs, cu_in, saving in ((xs, None, True), (long_pack, cu_long, True), (packed, cu, False)):
        off = _outputs_and_grads(monkeypatch, inputs, cu_in, {**env, SAVE: "off"})
        on, names = _cuda_kernels_run(lambda: _outputs_and_grads(monkeypatch, inputs, cu_in, {**env, SAVE: "on"}))
        for i, (a, b) in enumerate(zip(on, off)):
            assert torch.equal(a, b), (case, i, float((a.float() - b.float()).abs().max()))
        transforms = [n for n in names if re.search(r"gd_prep(16|_compact)?_kernel", n)]
        assert len(transforms) == (1 if saving else 2), names
    with monkeypatch.context() as mp:
        for key, val in env.items():
            mp.setenv(key, val)
        _check(dtype, *xs)


def test_saving_backward_with_one_output_in_the_loss(monkeypatch):
    """Only o or only the final state in the loss: the other's gradient reaches the backward as
    None (the saving op does not materialise gradients), the same as zeros."""
    require_kernel("cuda")
    xs = _inputs(2, 150, 2, 64, 64, 1.0, torch.bfloat16, seed=230)
    for loss in (lambda o, ht: o.float().sum(), lambda o, ht: (ht * ht).sum()):
        per = {}
        for save in ("on", "off"):
            monkeypatch.setenv(SAVE, save)
            leaves = [x.clone().requires_grad_() for x in xs]
            o, ht = hk.chunk_gated_delta(*leaves[:5], initial_state=leaves[5], output_final_state=True)
            per[save] = torch.autograd.grad(loss(o, ht), leaves)
        for a, b in zip(per["on"], per["off"]):
            assert torch.equal(a, b)


def test_saving_ops_opcheck_and_saved_list():
    """opcheck of both ops (the fake's scratch rows: B·⌈T/64⌉, or the cu_seqlens bound), the
    saved list's shapes, and the backward op on it against the recomputing backward op."""
    require_kernel("cuda")
    from horizonstream_kernels.gated_delta import _saved_shapes, saved_chunk_rows
    fwd = torch.ops.horizonstream.chunk_gated_delta_fwd_saving
    bwd = torch.ops.horizonstream.chunk_gated_delta_bwd_saved
    cu, packed = _packed(240, dtype=torch.bfloat16, K=64, V=48)
    for xs, cu_in in ((_inputs(1, 70, 2, 64, 64, 1.0, torch.float32, seed=241), None), (packed, cu)):
        q, k, v, g, beta, h0 = xs
        args = [x.clone().requires_grad_() for x in (q, k, v, g, beta)]
        torch.library.opcheck(fwd, (*args, 0.125, h0.clone().requires_grad_(), cu_in),
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
        o, ht, saved = fwd(q, k, v, g, beta, 0.125, h0, cu_in)
        rows = saved_chunk_rows(q.shape[0], q.shape[1], cu_in)
        assert [tuple(x.shape) for x in saved] == _saved_shapes(rows, q.shape[2], q.shape[3], v.shape[3])
        assert all(x.dtype == torch.float32 and x.is_contiguous() for x in saved)
        o_ref, ht_ref = torch.ops.horizonstream.chunk_gated_delta_fwd(q, k, v, g, beta, 0.125, h0, cu_in)
        assert torch.equal(o, o_ref) and torch.equal(ht, ht_ref)
        do, dht = torch.randn_like(v), torch.randn_like(ht)
        torch.library.opcheck(bwd, (q, k, v, g, beta, do, dht, 0.125, h0, cu_in, saved),
                              test_utils=("test_schema", "test_faketensor"))
        got = bwd(q, k, v, g, beta, do, dht, 0.125, h0, cu_in, saved)
        want = torch.ops.horizonstream.chunk_gated_delta_bwd(q, k, v, g, beta, do, dht, 0.125, h0, cu_in)
        for a, b in zip(got, want):
            assert torch.equal(a, b)
    # the bound over PACKED_LENS' 2 + 0 + 1 + 2 + 1 + 4 = 10 chunks
    assert saved_chunk_rows(1, sum(PACKED_LENS), cu) == (462 + 63 * 6) // 64 == 13


def test_saving_rejects_bad_saved_lists_and_values(monkeypatch):
    require_kernel("cuda")
    q, k, v, g, beta, h0 = _inputs(1, 100, 2, 64, 64, 1.0, torch.bfloat16, seed=250)
    _, _, saved = torch.ops.horizonstream.chunk_gated_delta_fwd_saving(q, k, v, g, beta, 0.125, h0, None)
    bwd = torch.ops.horizonstream.chunk_gated_delta_bwd_saved
    do = torch.randn_like(v)
    with pytest.raises(RuntimeError, match="saved must be the 10 tensors that chunk_gated_delta_fwd_saving returns"):
        bwd(q, k, v, g, beta, do, None, 0.125, h0, None, saved[:9])
    for i, bad, name in ((3, saved[3].half(), "new_v"), (6, saved[6][:, :1].contiguous(), "states"),
                         (7, saved[7].transpose(-1, -2), "M"), (0, saved[0].cpu(), "qe")):
        wrong = list(saved)
        wrong[i] = bad
        with pytest.raises(RuntimeError, match=rf"saved\[{i}\] \({name}\) must be a contiguous, 16-byte aligned fp32"):
            bwd(q, k, v, g, beta, do, None, 0.125, h0, None, wrong)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g, beta)]
    monkeypatch.setenv(SAVE, "maybe")
    with pytest.raises(ValueError, match="HORIZONSTREAM_GD_SAVE_SCRATCH must be on or off, got 'maybe'"):
        hk.chunk_gated_delta(*leaves)
    # on: the saving op runs (and its transform once); off: the recomputing pair (twice)
    for save, transforms in (("on", 1), ("off", 2)):
        monkeypatch.setenv(SAVE, save)

        def step():
            o, _ = hk.chunk_gated_delta(*leaves)
            o.float().sum().backward()

        _, names = _cuda_kernels_run(step)
        assert len([n for n in names if "gd_prep16_kernel" in n]) == transforms, (save, names)


# HORIZONSTREAM_GD_OVERLAP32=on (the default since run 31): fp32 inputs' split state pass beside the compact
# transform, following its byte flags: the same output, final state and gradients bit for bit as
# off (the same kernels' values; the walk only waits), at the release width (64 walk blocks),
# with resets and packed (short sequences, and long ones that take the saved scratch), with
# and without gradients and the saved scratch, and the serial diagnostic; the flags were filled
# (the overlap ran); not with 3 or 4 copy stages; fp16 and bf16 inputs are not affected; a bad
# value raises.
OV32 = "HORIZONSTREAM_GD_OVERLAP32"


def test_overlap32_is_the_forward_without_it(monkeypatch):
    require_kernel("cuda")
    if torch.cuda.get_device_properties(0).multi_processor_count <= 64:
        pytest.skip("the op overlaps only where its walk has fewer blocks than the GPU has SMs: "
                    "the release width's 64 never do here (an H100 or H200 has 132)")
    monkeypatch.delenv("HORIZONSTREAM_GD_FUSED_OUTPUT", raising=False)
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "bf16x3")
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
    cu, packed = _packed(260, dtype=torch.float32)
    # long sequences: the saved scratch applies to the pack too
    cu_long, long_pack = _packed(263, dtype=torch.float32, lens=LONG_PACKED_LENS, strength=0.5)
    cases = [(_inputs(1, 3000, 16, 64, 64, 0.3, torch.float32, seed=261), None),
             (_inputs(2, 300, 2, 64, 32, 0.5, torch.float32, seed=262, gate_mode="resets"), None),
             (packed, cu), (long_pack, cu_long)]

    def forward(choice, xs, cu_in, **env):
        return _forward_with(monkeypatch, xs, cu_in, {OV32: choice, **env})

    flags = lambda names: any("FillFunctor<unsigned char>" in n for n in names)  # noqa: E731
    for xs, cu_in in cases:
        off = forward("off", xs, cu_in)
        got, names = _cuda_kernels_run(lambda: forward("on", xs, cu_in))
        assert flags(names) and any("gd_prep_compact_kernel" in n for n in names), names
        assert torch.equal(got[0], off[0]) and torch.equal(got[1], off[1])
        got = forward("on", xs, cu_in, HORIZONSTREAM_GD_OVERLAP="serial")
        assert torch.equal(got[0], off[0]) and torch.equal(got[1], off[1])
        for save in ("on", "off"):
            want = _outputs_and_grads(monkeypatch, xs, cu_in, {OV32: "off", SAVE: save})
            got, names = _cuda_kernels_run(lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {OV32: "on", SAVE: save}))
            assert flags(names), (save, names)
            for a, b in zip(got, want):
                assert torch.equal(a, b), save
    # 3 or 4 copy stages (the overlap is for 2 stages only: with the tiled operands no compact
    # block would fit beside a walk block): not overlapped, the same values
    xs = cases[1][0]
    for stages in ("3", "4"):
        off = forward("off", xs, None, HORIZONSTREAM_GD_STATE16_STAGES=stages)
        got, names = _cuda_kernels_run(lambda: forward("on", xs, None, HORIZONSTREAM_GD_STATE16_STAGES=stages))
        assert not flags(names) and torch.equal(got[0], off[0]) and torch.equal(got[1], off[1]), stages
    # fp16 (the fp64-gate transform, or the compact one under GD_PREP=fp32) and bf16 inputs:
    # nothing changes, no flags for fp16
    for dtype, env in ((torch.float16, {}), (torch.float16, {"HORIZONSTREAM_GD_PREP": "fp32"}), (torch.bfloat16, {})):
        ys = [x.to(dtype) if x.dtype == torch.float32 and i < 3 else x for i, x in enumerate(xs)]
        off = forward("off", ys, None, **env)
        got, names = _cuda_kernels_run(lambda: forward("on", ys, None, **env))
        assert torch.equal(got[0], off[0]) and torch.equal(got[1], off[1])
        if dtype == torch.float16:
            assert not flags(names), (env, names)
    monkeypatch.setenv(OV32, "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_OVERLAP32 must be on or off, got 'yes'"):
        hk.chunk_gated_delta(*xs[:5])


# HORIZONSTREAM_GD_COMPACT_WU=bf16x3 (the default): the compact transform's W and U on bf16 pairs
# for fp32 inputs: forward and every gradient within the fp32 bounds of the fp64 recurrence, o and
# the final state close to tf32x3's, at the release width (overlapped and not), with resets, K =
# 128 (two k tiles) and 32, V = 48, packed, with and without the saved scratch, and traced;
# fp16 and bf16 inputs unchanged bit for bit; the in-op preparation's transform (GD_FUSED_PREPARE32)
# follows the knob, bit for bit the two ops' under each choice; a bad value raises.
WU = "HORIZONSTREAM_GD_COMPACT_WU"


def _compact_wu16_launched(names):
    """Whether a gd_prep_compact_kernel launch in `names` has kWU16 (its sixth template argument)."""
    return any(_is_true(a[5]) for a in _template_args(names, "gd_prep_compact_kernel", 7))


def _compact_async_launched(names):
    """Whether a gd_prep_compact_kernel launch in `names` has kAsync (its seventh template argument)."""
    return any(_is_true(a[6]) for a in _template_args(names, "gd_prep_compact_kernel", 7))


def test_compact_wu16_against_the_recurrence(monkeypatch, tmp_path):
    require_kernel("cuda")
    for var in ("HORIZONSTREAM_GD_PREP", "HORIZONSTREAM_GD_STATE16_STAGES", "HORIZONSTREAM_GD_OVERLAP32"):
        monkeypatch.delenv(var, raising=False)
    cu, packed = _packed(290, dtype=torch.float32)
    cases = [(_inputs(1, 3000, 16, 64, 64, 0.3, torch.float32, seed=291), None,
              {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_STATE32": "bf16x3"}),
             (_inputs(1, 3000, 16, 64, 64, 0.3, torch.float32, seed=291), None, {}),
             (_inputs(2, 301, 2, 64, 48, 0.5, torch.float32, seed=292, gate_mode="resets"), None,
              {"HORIZONSTREAM_GD_STATE32": "bf16x3"}),
             (_inputs(1, 200, 2, 128, 64, 1.0, torch.float32, seed=293), None, {}),
             (_inputs(2, 150, 3, 32, 64, 1.5, torch.float32, seed=294), None, {}),
             (packed, cu, {"HORIZONSTREAM_GD_STATE32": "bf16x3"})]

    def forward(choice, xs, cu_in, **env):
        return _forward_with(monkeypatch, xs, cu_in, {WU: choice, **env})

    for xs, cu_in, env in cases:
        want = forward("tf32x3", xs, cu_in, **env)
        got, names = _cuda_kernels_run(lambda: forward("bf16x3", xs, cu_in, **env))
        assert _compact_wu16_launched(names), (env, names)
        assert rel_err(got[0], want[0]) < 1e-4 and rel_err(got[1], want[1]) < 1e-4, env
        with monkeypatch.context() as mp:
            for key, val in {WU: "bf16x3", **env}.items():
                mp.setenv(key, val)
            for save in ("on", "off"):
                mp.setenv(SAVE, save)
                _check(torch.float32, *xs, cu=cu_in)
    # traced (the staged loads' traced instantiations with kWU16; the async loads, the default
    # since run 38, have their own, tested in test_compact_async_loads_are_bit_for_bit)
    xs = cases[0][0]
    path = tmp_path / "wu16.bin"
    staged = {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_STATE32": "bf16x3",
              "HORIZONSTREAM_GD_COMPACT_LOADS": "sync"}
    got, names = _cuda_kernels_run(lambda: forward("bf16x3", xs, None, **staged, HORIZONSTREAM_GD_TRACE=str(path)))
    assert not _compact_async_launched(names) and _compact_wu16_launched(names), names
    want = forward("bf16x3", xs, None, **staged)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    trace = gd_trace.read_trace(path)
    assert trace.overlapped and (trace.prep[:, 3:] > 0).all()
    # other dtypes and the in-op preparation's transform: unchanged
    xs = cases[2][0]
    for dtype in (torch.float16, torch.bfloat16):
        ys = [x.to(dtype) if x.dtype == torch.float32 and i < 3 else x for i, x in enumerate(xs)]
        want = forward("tf32x3", ys, None, HORIZONSTREAM_GD_PREP="fp32")
        got, names = _cuda_kernels_run(lambda: forward("bf16x3", ys, None, HORIZONSTREAM_GD_PREP="fp32"))
        assert not _compact_wu16_launched(names) and torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    raw = _raw_gate_inputs(1, 500, 4, 64, 64, torch.float32, torch.float32, seed=295)
    for choice in ("tf32x3", "bf16x3"):
        with monkeypatch.context() as mp:
            mp.setenv(WU, choice)
            mp.setenv("HORIZONSTREAM_GD_FUSED_PREPARE32", "off")
            want = _release_forward(raw)
            mp.setenv("HORIZONSTREAM_GD_FUSED_PREPARE32", "on")
            got, names = _cuda_kernels_run(lambda: _release_forward(raw))
        assert not any("prepare_kernel" in n for n in names), names
        assert _compact_wu16_launched(names) == (choice == "bf16x3"), (choice, names)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), choice
    monkeypatch.setenv(WU, "tf16")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_COMPACT_WU must be bf16x3 or tf32x3, got 'tf16'"):
        hk.chunk_gated_delta(*xs[:5])


# HORIZONSTREAM_GD_COMPACT_LOADS=async (the default since run 38): the compact transform takes its k, q and g tiles
# by cp.async (16-byte pieces where q, k and g are 16-byte aligned and K is a multiple of 4, else
# 4-byte ones) and transforms them in place; nothing else changes, so o, the final state and
# every gradient are bit for bit the staged loads': the release width (overlapped and not),
# resets with V = 48, K = 128 (two k tiles), 32 and 36 (rows of 144 bytes), packed, with and
# without the saved scratch (the backward's recomputed transform), q, k and g off alignment
# (4-byte pieces; forward only: the gradient helper copies its inputs), fp16 inputs through
# HORIZONSTREAM_GD_PREP=fp32 (no cp.async there), and the in-op preparation's transform with and
# without dt_bias, aligned and not; traced (its own traced instantiations, overlapped and not);
# with tf32x3 W and U the staged loads; a bad value raises.
LOADS = "HORIZONSTREAM_GD_COMPACT_LOADS"


def _off_alignment(x):
    """x's values in a tensor whose data starts one element past an allocation's start."""
    buf = torch.empty(x.numel() + 1, dtype=x.dtype, device=x.device)
    y = buf[1:].view_as(x)
    y.copy_(x)
    return y


def test_compact_async_loads_are_bit_for_bit(monkeypatch, tmp_path):
    require_kernel("cuda")
    for var in ("HORIZONSTREAM_GD_PREP", "HORIZONSTREAM_GD_STATE16_STAGES", "HORIZONSTREAM_GD_OVERLAP32"):
        monkeypatch.delenv(var, raising=False)
    cu, packed = _packed(300, dtype=torch.float32)
    wide = _inputs(1, 3000, 16, 64, 64, 0.3, torch.float32, seed=301)
    resets = _inputs(2, 301, 2, 64, 48, 0.5, torch.float32, seed=302, gate_mode="resets")
    # (the overlap needs the split walk: GD_STATE32=bf16x3, which the module's fixture pins to tf32)
    beside = {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_STATE32": "bf16x3"}
    cases = [(wide, None, beside), (wide, None, {"HORIZONSTREAM_GD_OVERLAP": "off"}),
             (resets, None, {}),
             (_inputs(1, 200, 2, 128, 64, 1.0, torch.float32, seed=303), None, {}),
             (_inputs(2, 150, 3, 32, 64, 1.5, torch.float32, seed=304), None, {}),
             (_inputs(1, 130, 2, 36, 64, 1.0, torch.float32, seed=306), None, {}),
             (packed, cu, {}),
             ([x.half() if i < 3 else x for i, x in enumerate(resets)], None, {"HORIZONSTREAM_GD_PREP": "fp32"})]
    monkeypatch.setenv(WU, "bf16x3")  # (the async loads' instantiations have bf16x3 W and U)
    flags = lambda names: any("FillFunctor<unsigned char>" in n for n in names)  # noqa: E731

    for xs, cu_in, env in cases:
        for save in ("on", "off"):
            want = _outputs_and_grads(monkeypatch, xs, cu_in, {LOADS: "sync", SAVE: save, **env})
            got, names = _cuda_kernels_run(
                lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {LOADS: "async", SAVE: save, **env}))
            assert any("gd_prep_compact_kernel" in n for n in names), (env, names)
            assert _compact_async_launched(names) == (xs[0].dtype == torch.float32), (env, names)
            assert flags(names) == (env is beside), (env, names)
            for a, b in zip(got, want):
                assert torch.equal(a, b), (env, save)
            assert torch.isfinite(got[0]).all()
        if xs[0].dtype == torch.float32:
            off = [_off_alignment(x) if i in (0, 1, 3) else x for i, x in enumerate(xs)]
            assert all(x.data_ptr() % 16 != 0 for x in off[:2])
            want = _forward_with(monkeypatch, off, cu_in, {LOADS: "sync", **env})
            got, names = _cuda_kernels_run(lambda: _forward_with(monkeypatch, off, cu_in, {LOADS: "async", **env}))
            assert _compact_async_launched(names), (env, names)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), env
    raw = _raw_gate_inputs(1, 500, 4, 64, 64, torch.float32, torch.float32, seed=305)
    for dt_too in (True, False):
        xs = raw if dt_too else raw[:6] + (None,) + raw[7:]
        off = tuple(_off_alignment(x) if i in (0, 1, 3) else x for i, x in enumerate(xs))
        for ys, env in ((xs, {}), (off, {}), (xs, beside)):
            with monkeypatch.context() as mp:
                for key, val in {"HORIZONSTREAM_GD_FUSED_PREPARE32": "on", LOADS: "sync", **env}.items():
                    mp.setenv(key, val)
                want = _release_forward(ys)
                mp.setenv(LOADS, "async")
                got, names = _cuda_kernels_run(lambda: _release_forward(ys))
            assert not any("prepare_kernel" in n for n in names) and _compact_async_launched(names), names
            assert flags(names) == (env is beside), (env, names)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), dt_too
    # with tf32x3 W and U the staged loads (the async form has bf16x3 W and U only); traced, the
    # async form's traced instantiations: the same values, every phase recorded
    xs = cases[2][0]
    _, names = _cuda_kernels_run(lambda: _forward_with(monkeypatch, xs, None, {LOADS: "async", WU: "tf32x3"}))
    assert not _compact_async_launched(names), names
    # (the trace needs the split walk: GD_STATE32=bf16x3 in both)
    for name, env in (("beside", beside), ("after", {"HORIZONSTREAM_GD_STATE32": "bf16x3"})):
        path = tmp_path / f"async_{name}.bin"
        want = _forward_with(monkeypatch, wide, None, {LOADS: "async", **env})
        got, names = _cuda_kernels_run(lambda: _forward_with(
            monkeypatch, wide, None, {LOADS: "async", **env, "HORIZONSTREAM_GD_TRACE": str(path)}))
        traced_async = [a for a in _template_args(names, "gd_prep_compact_kernel", 7)
                        if _is_true(a[4]) and _is_true(a[6])]
        assert traced_async, names
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), env
        trace = gd_trace.read_trace(path)
        assert trace.overlapped == (env is beside) and (trace.prep[:, 3:] > 0).all(), env
    monkeypatch.setenv(LOADS, "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_COMPACT_LOADS must be async or sync, got 'yes'"):
        hk.chunk_gated_delta(*wide[:5])


# HORIZONSTREAM_GD_OUTPUT32=bf16x3 (the default): the output kernel for fp32 inputs at K = 64 and V
# a multiple of 4 splits its four tiles into bf16 pairs on the way into shared memory and runs both
# products in bf16x3 (gd_output_kernel16x3) instead of 3xTF32: O within 3e-5 of tf32x3's and within
# the fp32 bound of the fp64 recurrence (gradients too); the final state and every gradient of a
# loss that does not weigh O by O bit for bit tf32x3's. The release width (overlapped and not),
# resets with V = 48, V = 36 (a V tile of 36 columns), two V tiles (V = 128; V = 96, the second
# of 32 columns), packed, with and
# without the saved scratch; K = 128, V = 30 and fp16 inputs keep gd_output_kernel; a bad value
# raises.
OUT32 = "HORIZONSTREAM_GD_OUTPUT32"


def test_output16x3_against_tf32x3_and_the_recurrence(monkeypatch):
    require_kernel("cuda")
    for var in ("HORIZONSTREAM_GD_PREP", "HORIZONSTREAM_GD_STATE16_STAGES", "HORIZONSTREAM_GD_OVERLAP32"):
        monkeypatch.delenv(var, raising=False)
    f32 = torch.float32
    cu, packed = _packed(310, dtype=f32)
    wide = _inputs(1, 3000, 16, 64, 64, 0.3, f32, seed=311)
    beside = {"HORIZONSTREAM_GD_OVERLAP": "on", "HORIZONSTREAM_GD_STATE32": "bf16x3"}
    cases = [(wide, None, beside), (wide, None, {}),
             (_inputs(2, 301, 2, 64, 48, 0.5, f32, seed=312, gate_mode="resets"), None, {}),
             (_inputs(1, 190, 3, 64, 36, 1.0, f32, seed=313), None, {}),
             (_inputs(1, 200, 2, 64, 128, 1.0, f32, seed=314), None, {"HORIZONSTREAM_GD_STATE32": "bf16x3"}),
             (_inputs(1, 150, 2, 64, 96, 1.0, f32, seed=318), None, {}),  # a second V tile of 32 columns
             (packed, cu, {})]
    split16x3 = lambda names: any("gd_output_kernel16x3" in n for n in names)  # noqa: E731
    for xs, cu_in, env in cases:
        for save in ("on", "off"):
            want, names = _cuda_kernels_run(
                lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {OUT32: "tf32x3", SAVE: save, **env}))
            assert not split16x3(names) and any("gd_output_kernel<" in n for n in names), (env, names)
            got, names = _cuda_kernels_run(
                lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {OUT32: "bf16x3", SAVE: save, **env}))
            assert split16x3(names), (env, names)
            assert rel_err(got[0], want[0]) < 3e-5, (env, rel_err(got[0], want[0]))
            assert not torch.equal(got[0], want[0]), env  # (two roundings: the knob took effect)
            assert torch.isfinite(got[0]).all()
            for a, b in zip(got[1:], want[1:]):
                assert torch.equal(a, b), (env, save)
        with monkeypatch.context() as mp:
            for key, val in {OUT32: "bf16x3", **env}.items():
                mp.setenv(key, val)
            _check(f32, *xs, cu=cu_in)
    others = [_inputs(1, 150, 2, 128, 64, 1.0, f32, seed=315), _inputs(1, 150, 2, 64, 30, 1.0, f32, seed=316),
              [x.half() if i < 3 else x for i, x in enumerate(_inputs(1, 150, 2, 64, 64, 1.0, f32, seed=317))]]
    for xs in others:
        _, names = _cuda_kernels_run(lambda: _forward_with(monkeypatch, xs, None, {OUT32: "bf16x3"}))
        assert not split16x3(names) and any("gd_output_kernel<" in n for n in names), names
    monkeypatch.setenv(OUT32, "tf16")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_OUTPUT32 must be bf16x3 or tf32x3, got 'tf16'"):
        hk.chunk_gated_delta(*wide[:5])


# HORIZONSTREAM_GD_TRACE for fp32 inputs (the compact transform's traced instantiations and the
# split walk) at the release width: the same values as untraced, one record per transform block
# with every phase's cycles, and the walk beside the transform (on) or after it (serial, off);
# the tiled-solve bit follows HORIZONSTREAM_GD_SOLVE; with the in-op preparation inside the
# transform (GD_FUSED_PREPARE32) nothing is traced (no file written).
def test_fp32_trace_at_the_release_width(monkeypatch, tmp_path):
    require_kernel("cuda")
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    if sms <= 64:
        pytest.skip("the op overlaps only where its walk has fewer blocks than the GPU has SMs: "
                    "the release width's 64 never do here (an H100 or H200 has 132)")
    # (the defaults of what decides the traced kernels: auto takes the split walk at 16 pairs, the
    # compact transform for fp32, tiles for the solve, the overlap at 2 stages)
    for var in ("HORIZONSTREAM_GD_STATE32", "HORIZONSTREAM_GD_PREP", "HORIZONSTREAM_GD_SOLVE",
                "HORIZONSTREAM_GD_STATE16_STAGES", "HORIZONSTREAM_GD_OVERLAP32"):
        monkeypatch.delenv(var, raising=False)
    # (the traced transform is the one with the preparation's own pass before it: the in-op
    # preparation inside it, the default since run 38, has no traced form)
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_PREPARE32", "off")
    raw = _raw_gate_inputs(1, 3000, 16, 64, 64, torch.float32, torch.float32, seed=281)
    o1, h1 = _release_forward(raw)

    def traced(name, **env):
        path = tmp_path / f"trace32_{name}.bin"
        with monkeypatch.context() as mp:
            for key, val in {"HORIZONSTREAM_GD_TRACE": str(path), **env}.items():
                mp.setenv(key, val)
            o2, h2 = _release_forward(raw)
        assert torch.equal(o2, o1) and torch.equal(h2, h1), name
        return path

    chunks = -(-3000 // 64)
    for mode in ("on", "serial", "off"):
        trace = gd_trace.read_trace(traced(mode, HORIZONSTREAM_GD_OVERLAP=mode))
        assert trace.overlapped == (mode == "on") and trace.prep.shape == (chunks * 16, 8), mode
        assert trace.walk.shape == (16 * 4, 4), mode
        for rec in (trace.prep, trace.walk):
            assert len(set(rec[:, 0].tolist())) <= sms and (rec[:, 2] > rec[:, 1]).all() and (rec[:, 1] > 0).all()
        assert (trace.prep[:, 3:] > 0).all() and trace.prep_tiled.all(), mode
        if mode == "on":
            assert trace.walk[:, 1].min() < trace.prep[:, 2].max()
        else:
            assert trace.walk[:, 1].min() >= trace.prep[:, 2].max(), mode
        _check_walk_steps(trace, chunks)
    trace = gd_trace.read_trace(traced("rows", HORIZONSTREAM_GD_OVERLAP="on", HORIZONSTREAM_GD_SOLVE="rows"))
    assert not trace.prep_tiled.any()
    path = traced("prepared", HORIZONSTREAM_GD_OVERLAP="on", HORIZONSTREAM_GD_FUSED_PREPARE32="on")
    assert not path.exists()


# HORIZONSTREAM_GD_FUSED_OUTPUT32=on (opt-in): fp32 inputs' split walk computes O itself (bf16x3
# products, written in fp32) and no gd_output_kernel runs; HORIZONSTREAM_GD_SPLIT_OPERANDS=direct
# (the default since run 36): the split forward walk's W and kdec fragments straight from its fp32 stage, with or
# without the fused output. The fused output: O within the fp32 bound of the fp64 recurrence
# (gradients too) and close to off's, the final state and every gradient bit for bit off's (the
# recurrence's products are the same instructions; the backward reads the same saved scratch, or
# recomputes it). direct: everything bit for bit the tiles' form's, both ways. With the overlap
# (the walk beside the flagged transform) and without, serial, at 3 copy stages, dense with T
# off the chunk grid, resets, packed (short and long sequences), with and without the saved
# scratch; the TF32 state pass, fp16 and bf16 inputs are not affected; bad values raise.
FO32 = "HORIZONSTREAM_GD_FUSED_OUTPUT32"
OPERANDS = "HORIZONSTREAM_GD_SPLIT_OPERANDS"


def _state16_direct(names):
    """Whether a gd_state16_kernel launch in `names` has kDirect (its sixth template argument)."""
    return any(_is_true(a[5]) for a in _template_args(names, "gd_state16_kernel", 7))


def _state16_groups(names):
    """The kGroups template argument (column groups of 16 per block) of every gd_state16_kernel
    launch in profiler kernel names."""
    return [int(a[6]) for a in _template_args(names, "gd_state16_kernel", 7)]


def test_fused_output32_and_direct_operands(monkeypatch):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_STATE32", "bf16x3")
    cu, packed = _packed(270, dtype=torch.float32)
    cu_long, long_pack = _packed(271, dtype=torch.float32, lens=LONG_PACKED_LENS, strength=0.5)
    cases = [(_inputs(1, 3000, 16, 64, 64, 0.3, torch.float32, seed=272), None),
             (_inputs(2, 301, 2, 64, 32, 0.5, torch.float32, seed=273, gate_mode="resets"), None),
             (_inputs(1, 190, 3, 64, 48, 8.0, torch.float32, seed=274), None),
             (packed, cu), (long_pack, cu_long)]

    def forward(choice, operands, xs, cu_in, **env):
        return _forward_with(monkeypatch, xs, cu_in, {FO32: choice, OPERANDS: operands, **env})

    output_kernel = lambda names: any("gd_output_kernel" in n for n in names)  # noqa: E731
    envs = ({"HORIZONSTREAM_GD_OVERLAP": "off"}, {"HORIZONSTREAM_GD_OVERLAP": "on"},
            {"HORIZONSTREAM_GD_OVERLAP": "serial"}, {"HORIZONSTREAM_GD_STATE16_STAGES": "3"},
            {"HORIZONSTREAM_GD_STATE16_STAGES": "4"})
    # the walk beside the transform on its flags (GD_OVERLAP32: fewer walk blocks than SMs, 2 stages)
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    flags = lambda names: any("FillFunctor<unsigned char>" in n for n in names)  # noqa: E731
    for n_case, (xs, cu_in) in enumerate(cases):
        walk_blocks = (xs[0].shape[0] if cu_in is None else len(cu_in) - 1) * xs[0].shape[2] * xs[2].shape[3] // 16
        for env in envs if n_case < 2 else envs[:2]:
            # (serial too sets the flags: the overlap's transform, with the walk after it)
            overlapped = env.get("HORIZONSTREAM_GD_OVERLAP") in ("on", "serial") and walk_blocks < sms
            off, names = _cuda_kernels_run(lambda: forward("off", "tiles", xs, cu_in, **env))
            assert output_kernel(names) and not _state16_direct(names), names
            got, names = _cuda_kernels_run(lambda: forward("on", "tiles", xs, cu_in, **env))
            assert not output_kernel(names) and _state16_launches(names) == (0, 1), (env, names)
            assert not _state16_direct(names) and flags(names) == overlapped, (env, names)
            assert torch.isfinite(got[0]).all()
            assert torch.equal(got[1], off[1]), env
            assert rel_err(got[0], off[0]) < 2e-5, (env, rel_err(got[0], off[0]))
            for choice, want in (("off", off), ("on", got)):
                got_d, names = _cuda_kernels_run(lambda: forward(choice, "direct", xs, cu_in, **env))
                assert output_kernel(names) == (choice == "off") and _state16_direct(names), (env, choice, names)
                assert flags(names) == overlapped, (env, choice, names)
                assert torch.equal(got_d[0], want[0]) and torch.equal(got_d[1], want[1]), (env, choice)
        # against the fp64 recurrence, gradients included (the default saved scratch, and without)
        with monkeypatch.context() as mp:
            mp.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
            for choice, operands in (("on", "tiles"), ("on", "direct"), ("off", "direct")):
                mp.setenv(FO32, choice)
                mp.setenv(OPERANDS, operands)
                for save in ("on", "off"):
                    mp.setenv(SAVE, save)
                    _check(torch.float32, *xs, cu=cu_in)
        for save in ("on", "off"):
            run = lambda choice, operands: _outputs_and_grads(  # noqa: E731
                monkeypatch, xs, cu_in, {FO32: choice, OPERANDS: operands, SAVE: save})
            want, on = run("off", "tiles"), run("on", "tiles")
            got, names = _cuda_kernels_run(lambda: run("on", "direct"))
            assert not output_kernel(names) and _state16_direct(names), (save, names)
            assert rel_err(on[0], want[0]) < 2e-5, save
            assert torch.equal(got[0], on[0]), save
            for a, b, c in zip(got[1:], want[1:], on[1:]):
                assert torch.equal(a, b) and torch.equal(c, b), save
            got = run("off", "direct")
            for a, b in zip(got, want):
                assert torch.equal(a, b), save
    # the TF32 state pass (its output kernel stays), fp16 (direct applies: the same values) and
    # bf16 inputs (neither applies)
    xs = cases[1][0]
    off = forward("off", "tiles", xs, None, HORIZONSTREAM_GD_STATE32="tf32")
    for choice, operands in (("on", "tiles"), ("off", "direct")):
        got, names = _cuda_kernels_run(lambda: forward(choice, operands, xs, None, HORIZONSTREAM_GD_STATE32="tf32"))
        assert output_kernel(names) and not _state16_direct(names), names
        assert torch.equal(got[0], off[0]) and torch.equal(got[1], off[1])
    for dtype in (torch.float16, torch.bfloat16):
        ys = [x.to(dtype) if x.dtype == torch.float32 and i < 3 else x for i, x in enumerate(xs)]
        off = forward("off", "tiles", ys, None)
        for choice, operands in (("on", "tiles"), ("off", "direct"), ("on", "direct")):
            got, names = _cuda_kernels_run(lambda: forward(choice, operands, ys, None))
            assert _state16_direct(names) == (dtype == torch.float16 and operands == "direct"), (dtype, names)
            assert torch.equal(got[0], off[0]) and torch.equal(got[1], off[1]), (dtype, choice, operands)
    monkeypatch.setenv(FO32, "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_FUSED_OUTPUT32 must be off or on, got 'yes'"):
        hk.chunk_gated_delta(*xs[:5])
    monkeypatch.setenv(FO32, "off")
    monkeypatch.setenv(OPERANDS, "yes")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_SPLIT_OPERANDS must be direct or tiles, got 'yes'"):
        hk.chunk_gated_delta(*xs[:5])


# ---- token recurrence (gated_delta_fwd: own forward kernel, the chunked backward) and step


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("T,K,V", [(1, 64, 64), (63, 64, 64), (200, 128, 128), (90, 100, 40),
                                   (40, 256, 256)])
def test_recurrent_kernel_matches_recurrence(dtype, T, K, V):
    require_kernel("cuda")
    _check(dtype, *_inputs(2, T, 3, K, V, 1.0, dtype, seed=T + K), op=hk.fused_recurrent_gated_delta)


def test_recurrent_kernel_varlen_and_strong_gates():
    require_kernel("cuda")
    lens = [70, 0, 1, 128, 63]
    cu = torch.tensor([0] + list(torch.tensor(lens).cumsum(0)), device="cuda")
    xs = _inputs(1, sum(lens), 2, 64, 64, 0.5, torch.float32, seed=6, n_states=len(lens),
                 gate_mode="resets")
    _check(torch.float32, *xs, cu=cu, op=hk.fused_recurrent_gated_delta)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("B,T,K", [(64, 1, 64), (3, 7, 64), (2, 64, 128)])
def test_step_continues_the_stream(dtype, B, T, K):
    """Steps of T tokens, in place on one state, equal one recurrence over the whole stream."""
    require_kernel("cuda")
    steps = 4
    q, k, v, g, beta, h0 = _inputs(B, steps * T, 4, K, 64, 1.0, dtype, seed=B * T)
    state = h0.clone()
    poison_cuda_cache("cuda")
    with torch.no_grad():
        outs = [hk.gated_delta_step(*(x[:, i * T:(i + 1) * T] for x in (q, k, v, g, beta)), state)
                for i in range(steps)]
    ro, rh = naive_recurrent_gated_delta(*(x.double() for x in (q, k, v, g, beta)),
                                         initial_state=h0.double(), output_final_state=True)
    o = torch.cat(outs, dim=1)
    assert o.dtype == dtype and state.dtype == torch.float32
    assert rel_err(o, ro) < FWD_TOL[dtype], rel_err(o, ro)
    assert rel_err(state, rh) < FWD_TOL[dtype], rel_err(state, rh)


def test_step_with_in_op_norm_and_gate_matches_cpu():
    require_kernel("cuda")
    B, T, H, K = 5, 3, 4, 64
    gen = torch.Generator(device="cuda").manual_seed(12)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    q, k, v, graw = r(B, T, H, K), r(B, T, H, K), r(B, T, H, K), r(B, T, H, K)
    beta = torch.sigmoid(r(B, T, H))
    A_log, dt_bias = r(H) * 0.5, r(H * K) * 0.5
    state = r(B, H, K, K) * 0.3
    state_cpu = state.cpu()
    o = hk.gated_delta_step(q, k, v, graw, beta, state, use_qk_l2norm_in_kernel=True,
                            A_log=A_log, dt_bias=dt_bias)
    co = hk.gated_delta_step(*(x.cpu() for x in (q, k, v, graw, beta)), state_cpu,
                             use_qk_l2norm_in_kernel=True, A_log=A_log.cpu(), dt_bias=dt_bias.cpu())
    assert rel_err(o.cpu(), co) < 1e-5 and rel_err(state.cpu(), state_cpu) < 1e-5


def test_opcheck_recurrent_and_step():
    require_kernel("cuda")
    q, k, v, g, beta, h0 = _inputs(2, 5, 2, 64, 64, 1.0, torch.float32, seed=10)
    torch.library.opcheck(torch.ops.horizonstream.gated_delta_fwd,
                          (*(x.requires_grad_() for x in (q, k, v, g, beta)), 0.125,
                           h0.requires_grad_(), None),
                          test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))
    torch.library.opcheck(torch.ops.horizonstream.gated_delta_step_,
                          (*(x.detach() for x in (q, k, v, g, beta)), h0.detach().clone(), 0.125),
                          test_utils=("test_schema", "test_faketensor"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_matches_fla_chunk_kda(dtype):
    """The drop-in claim: fla's chunk_kda and ours, called with the same keywords (release
    flags, initial state, varlen), give the same outputs and states (both against fp64)."""
    require_kernel("cuda")
    chunk_kda = pytest.importorskip("fla.ops.kda").chunk_kda
    lens = [300, 77, 150]
    T, H, K = sum(lens), 4, 64
    cu = torch.tensor([0] + list(torch.tensor(lens).cumsum(0)), device="cuda")
    gen = torch.Generator(device="cuda").manual_seed(31)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    q, k, v, graw = (r(1, T, H, K).to(dtype) for _ in range(4))
    beta = torch.sigmoid(r(1, T, H)).to(dtype)
    A_log = torch.empty(H, device="cuda").uniform_(1, 16, generator=gen).log()
    dt = torch.exp(torch.empty(H * K, device="cuda").uniform_(0, 1, generator=gen) * 4.6 - 6.9)
    dt_bias = dt + torch.log(-torch.expm1(-dt))
    h0 = r(len(lens), H, K, K) * 0.1
    kw = dict(initial_state=h0, output_final_state=True, use_qk_l2norm_in_kernel=True,
              use_gate_in_kernel=True, A_log=A_log, dt_bias=dt_bias, cu_seqlens=cu)
    o, ht = hk.chunk_gated_delta(q=q, k=k, v=v, g=graw, beta=beta, **kw)
    fo, fht = chunk_kda(q=q, k=k, v=v, g=graw, beta=beta, **kw)
    ro, rh = naive_recurrent_gated_delta(*(x.double() for x in (q, k, v, graw, beta)),
                                         initial_state=h0.double(), output_final_state=True,
                                         use_qk_l2norm_in_kernel=True, A_log=A_log.double(),
                                         dt_bias=dt_bias.double(), cu_seqlens=cu)
    ours, theirs = rel_err(o, ro), rel_err(fo, ro)
    assert ours < FWD_TOL[dtype] and rel_err(ht, rh) < FWD_TOL[dtype], (ours, rel_err(ht, rh))
    # fla as a sanity check of the comparison itself (its own error at this dtype)
    assert theirs < 5 * FWD_TOL[dtype] and rel_err(fht, rh) < 5 * FWD_TOL[dtype], (theirs, rel_err(fht, rh))


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("K", [64, 100, 256])
def test_fused_prepare_matches_the_cpu_definition(dtype, K):
    """The fused norm + gate kernel (gated_delta_prepare) against its CPU definition, outputs
    and gradients, with g in q's dtype and in fp32."""
    require_kernel("cuda")
    op = torch.ops.horizonstream.gated_delta_prepare
    gen = torch.Generator(device="cuda").manual_seed(K)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    H = 3
    q, k = r(2, 37, H, K).to(dtype), r(2, 37, H, K).to(dtype)
    for g in (r(2, 37, H, K).to(dtype), r(2, 37, H, K)):
        A_log, dt_bias = r(H) * 0.5, r(H * K) * 0.5
        leaves = [x.clone().requires_grad_() for x in (q, k, g, A_log, dt_bias)]
        cpu_leaves = [x.detach().cpu().requires_grad_() for x in (q, k, g, A_log, dt_bias)]
        poison_cuda_cache("cuda")
        outs = op(*leaves, True, True)
        ref = op(*cpu_leaves, True, True)
        tol = 1e-5 if dtype == torch.float32 else 1e-2
        for a, b in zip(outs, ref):
            assert a.dtype == b.dtype and rel_err(a.cpu(), b) < tol
        ws = [torch.randn(o.shape, generator=torch.Generator().manual_seed(1)) for o in ref]
        got = torch.autograd.grad(sum((o.float().cpu() * w).sum() for o, w in zip(outs, ws)), leaves)
        want = torch.autograd.grad(sum((o.float() * w).sum() for o, w in zip(ref, ws)), cpu_leaves)
        for a, b in zip(got, want):
            assert rel_err(a.cpu(), b) < (1e-5 if dtype == torch.float32 else 2e-2)
    torch.library.opcheck(op, (q.float(), k.float(), g, A_log, dt_bias, True, True),
                          test_utils=("test_schema", "test_faketensor", "test_autograd_registration"))


@pytest.mark.parametrize("kernel", ["scalar", "vec4", ""], ids=["scalar", "vec4", "default"])
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("l2norm,gate", [(True, False), (False, True), (True, True)], ids=["norm", "gate", "both"])
def test_fused_prepare_backward_kernel(monkeypatch, kernel, dtype, l2norm, gate):
    """gated_delta_prepare's CUDA backward (gated_delta_prepare_bwd) against the PyTorch
    formula of the CPU path, for the norm alone, the gate alone and both, the gate in q's dtype
    with dt_bias and in fp32 without; T long enough that the A_log / dt_bias sums span many
    token ranges (partials), here 9 tokens each, so that vec4's last row pair of a range is half
    empty (as at the release shape), and a few ranges are empty. The partials are summed in a
    fixed order: two calls give identical gradients. opcheck of the backward op. Both kernels
    (HORIZONSTREAM_GD_PREPARE_BWD: the scalar one, and vec4, a half-warp per row at K = 64),
    each shown to have run by the profiler."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_PREPARE_BWD", kernel)
    op = torch.ops.horizonstream.gated_delta_prepare
    gen = torch.Generator(device="cuda").manual_seed(7)
    r = lambda *s: torch.randn(*s, device="cuda", generator=gen)  # noqa: E731
    B, T, H, K = 2, 1500, 3, 64
    q, k = r(B, T, H, K).to(dtype), r(B, T, H, K).to(dtype)
    A_log, dt_bias = r(H) * 0.5, r(H * K) * 0.5
    variants = [(dtype, True), (torch.float32, False)] if gate else [(dtype, True)]
    for g_dtype, with_dt in variants:
        g = r(B, T, H, K).to(g_dtype)
        inputs = [q, k, g, A_log, dt_bias if with_dt else None]
        wrt = ([0, 1] if l2norm else []) + ([2, 3] if gate else []) + ([4] if gate and with_dt else [])

        def grads(device):
            leaves = [x.detach().to(device).requires_grad_() if x is not None else None for x in inputs]
            outs = op(*leaves, l2norm, gate)
            w = torch.Generator().manual_seed(1)
            loss = sum((o.float() * torch.randn(o.shape, generator=w).to(device)).sum() for o in outs if o.numel())
            return torch.autograd.grad(loss, [leaves[i] for i in wrt])

        got, names = _cuda_kernels_run(lambda: grads("cuda"))
        if kernel in ("vec4", ""):  # unset: the default, vec4
            assert any("prepare_bwd_vec4_kernel" in n for n in names), names
        else:
            assert any("prepare_bwd_kernel" in n for n in names), names
            assert not any("prepare_bwd_vec4_kernel" in n for n in names), names
        again, want = grads("cuda"), grads("cpu")
        for i, a, a2, b in zip(wrt, got, again, want):
            assert a.dtype == b.dtype and a.shape == b.shape, i
            assert torch.equal(a, a2), f"input {i}: the fused backward is not deterministic"
            assert rel_err(a.cpu(), b) < (1e-5 if dtype == torch.float32 else 2e-2), (i, g_dtype, with_dt)
    empty = q.new_empty(0)
    dqn, dkn = (r(B, T, H, K).to(dtype), r(B, T, H, K).to(dtype)) if l2norm else (empty, empty)
    dge = r(B, T, H, K) if gate else empty.float()
    torch.library.opcheck(torch.ops.horizonstream.gated_delta_prepare_bwd,
                          (q, k, g, A_log, dt_bias, dqn, dkn, dge, l2norm, gate),
                          test_utils=("test_schema", "test_faketensor"))


def test_vec4_prepare_backward_takes_the_scalar_kernel_off_k64(monkeypatch):
    """vec4 covers K = 64 only: K = 128 runs the scalar kernel, with its gradients."""
    require_kernel("cuda")
    q = torch.randn(1, 300, 2, 128, device="cuda", requires_grad=True)
    k = torch.randn(1, 300, 2, 128, device="cuda", requires_grad=True)

    def grads(choice):
        monkeypatch.setenv("HORIZONSTREAM_GD_PREPARE_BWD", choice)
        qn, kn, _ = torch.ops.horizonstream.gated_delta_prepare(q, k, q.detach(), None, None, True, False)
        return torch.autograd.grad(qn.sum() + (kn * kn).sum(), [q, k])

    got, names = _cuda_kernels_run(lambda: grads("vec4"))
    assert any("prepare_bwd_kernel" in n for n in names) and not any("vec4" in n for n in names), names
    for a, b in zip(got, grads("scalar")):
        assert torch.equal(a, b)


def test_bad_prepare_backward_choice_raises(monkeypatch):
    require_kernel("cuda")
    q = torch.randn(1, 20, 2, 64, device="cuda", requires_grad=True)
    k = torch.randn(1, 20, 2, 64, device="cuda", requires_grad=True)
    qn, kn, _ = torch.ops.horizonstream.gated_delta_prepare(q, k, q.detach(), None, None, True, False)
    monkeypatch.setenv("HORIZONSTREAM_GD_PREPARE_BWD", "simd")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_PREPARE_BWD must be vec4 or scalar, got 'simd'"):
        (qn.sum() + kn.sum()).backward()


def test_reference_backend_on_cuda_takes_fp64_with_the_in_op_gate():
    """backend="reference" never goes through the fused preparation kernel (fp32/bf16/fp16,
    K ≤ 256 only), so fp64 on CUDA with the in-op norm and gate keeps working; and fp32 q with
    an fp64 gate input takes the PyTorch preparation on the kernel path."""
    require_kernel("cuda")
    q, k, v, g, beta, h0 = (x.double() for x in _inputs(1, 50, 2, 64, 64, 1.0, torch.float32, seed=13))
    A_log, dt_bias = torch.zeros(2, device="cuda", dtype=torch.float64), torch.zeros(128, device="cuda", dtype=torch.float64)
    o, _ = hk.chunk_gated_delta(q, k, v, g, beta, use_qk_l2norm_in_kernel=True, A_log=A_log,
                                dt_bias=dt_bias, backend="reference")
    ro, _ = naive_recurrent_gated_delta(q, k, v, g, beta, use_qk_l2norm_in_kernel=True, A_log=A_log, dt_bias=dt_bias)
    assert rel_err(o, ro) < 1e-10
    o32, _ = hk.chunk_gated_delta(q.float(), k.float(), v.float(), g, beta.float(),
                                  use_qk_l2norm_in_kernel=True, A_log=A_log.float(), dt_bias=dt_bias.float())
    assert rel_err(o32, ro) < FWD_TOL[torch.float32]


# HORIZONSTREAM_GD_SOLVE: the UT transform's solve by register tiles (tiled; auto's choice in
# every transform since run 28) adds each output's terms in the same order as the row form
# (rows): every output and gradient is the same bit
# for bit, in each of the three transforms (bf16; compact, auto's for fp32 inputs; fp64-gate,
# auto's for fp16), through the plain and the exact (reset gates) paths, the overlapped fused
# forward, a packed batch and the backward's recomputation; a bad value raises.
@pytest.mark.parametrize("dtype,prep", [(torch.bfloat16, "auto"), (torch.bfloat16, "fp32"), (torch.bfloat16, "fp64"),
                                        (torch.float32, "auto"), (torch.float16, "auto")], ids=str)
def test_tiled_solve_is_the_row_solve(monkeypatch, dtype, prep):
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP", prep)
    kernel = {"auto": "gd_prep16_kernel" if dtype == torch.bfloat16 else
              "gd_prep_compact_kernel" if dtype == torch.float32 else "gd_prep_kernel",
              "fp32": "gd_prep_compact_kernel", "fp64": "gd_prep_kernel"}[prep]
    cu, packed = _packed(111, dtype=dtype)
    cases = [(_inputs(2, 300, 2, 64, 64, 1.0, dtype, seed=112), None),
             (_inputs(1, 500, 3, 64, 32, 0.5, dtype, seed=113, gate_mode="resets"), None),
             (packed, cu)]
    for xs, cu_in in cases:
        for env in ({}, {"HORIZONSTREAM_GD_FUSED_OUTPUT": "on", "HORIZONSTREAM_GD_OVERLAP": "on"}):
            rows = _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_SOLVE": "rows", **env})
            for choice in ("tiled", "auto"):
                other, names = _cuda_kernels_run(
                    lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_SOLVE": choice, **env}))
                assert any(kernel in n for n in names), (kernel, names)
                for a, b in zip(rows, other):
                    assert torch.equal(a, b), (choice, env)
    if dtype != torch.bfloat16 or prep != "auto":
        return
    raw = _raw_gate_inputs(1, 3000, 16, 64, 64, torch.bfloat16, torch.bfloat16, seed=114)
    monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", "rows")
    o0, h0_ = _release_forward(raw)
    monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", "tiled")
    o1, h1 = _release_forward(raw)
    assert torch.equal(o0, o1) and torch.equal(h0_, h1)
    monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", "blocks")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_SOLVE must be auto, tiled, rows or mma, got 'blocks'"):
        _release_forward(raw)


# HORIZONSTREAM_GD_SOLVE=mma (opt-in): gd_prep16's off-diagonal blocks of the solve on tensor cores
# (3xTF32 products, fp32 accumulation), so not the row solve's bits: every output and gradient
# within the bf16 bounds of the fp64 recurrence, and close to the row solve's (a few bf16 roundings
# of W, U and the outputs may go the other way: far inside the bounds), through the plain and the
# exact (reset gates) paths, a packed batch, the overlapped fused forward and the saved scratch,
# and not all of them equal to it bit for bit (the knob reaches the kernel); the release forward
# (fused output, beside the walk where the GPU has the SMs), traced, runs the mma form; fp32 and
# fp16 inputs' transforms have no mma form: their values under mma are those under tiled.
MMA_CLOSE = 2e-3
# the forward forms the solve tests run: plain, overlapped with the fused output, saving the scratch
SOLVE_ENVS = ({}, {"HORIZONSTREAM_GD_FUSED_OUTPUT": "on", "HORIZONSTREAM_GD_OVERLAP": "on"},
              {"HORIZONSTREAM_GD_SAVE_SCRATCH": "on"})


def _solve_cases(seed, strong=False):
    """bf16 (inputs, cu_seqlens) for the solve tests: plain, reset gates, (strong decay,) packed;
    seeds seed + 1, + 2, (+ 3,) and seed for the pack."""
    cu, packed = _packed(seed)
    cases = [(_inputs(2, 300, 2, 64, 64, 1.0, torch.bfloat16, seed=seed + 1), None),
             (_inputs(1, 500, 3, 64, 32, 0.5, torch.bfloat16, seed=seed + 2, gate_mode="resets"), None)]
    if strong:
        cases.append((_inputs(1, 400, 2, 64, 64, 8.0, torch.bfloat16, seed=seed + 3), None))
    return cases + [(packed, cu)]


def test_mma_solve(monkeypatch, tmp_path):
    require_kernel("cuda")
    monkeypatch.delenv("HORIZONSTREAM_GD_PREP", raising=False)
    differ = 0
    for xs, cu_in in _solve_cases(121, strong=True):
        for env in SOLVE_ENVS:
            rows = _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_SOLVE": "rows", **env})
            mma, names = _cuda_kernels_run(
                lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_SOLVE": "mma", **env}))
            assert any("gd_prep16_kernel" in n for n in names), names
            for i, (a, b) in enumerate(zip(rows, mma)):
                assert torch.isfinite(b).all(), (i, env)
                assert rel_err(b, a) < MMA_CLOSE, (i, env, rel_err(b, a))
                differ += not torch.equal(a, b)
        with monkeypatch.context() as mp:
            mp.setenv("HORIZONSTREAM_GD_SOLVE", "mma")
            _check(torch.bfloat16, *xs, cu=cu_in)
    assert differ > 0  # (mma's products round otherwise than the rows' fma chains somewhere)
    # the release forward (the fused preparation and output, the overlap where the GPU has the
    # SMs: the file's fixture pins the output off), traced
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "on")
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
    raw = _raw_gate_inputs(1, 3000, 16, 64, 64, torch.bfloat16, torch.bfloat16, seed=125)
    monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", "rows")
    o0, h0_ = _release_forward(raw)
    monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", "mma")
    o1, h1 = _release_forward(raw)
    assert rel_err(o1, o0) < MMA_CLOSE and rel_err(h1, h0_) < MMA_CLOSE
    path = tmp_path / "trace_mma.bin"
    monkeypatch.setenv("HORIZONSTREAM_GD_TRACE", str(path))
    o2, h2 = _release_forward(raw)
    monkeypatch.delenv("HORIZONSTREAM_GD_TRACE")
    assert torch.equal(o2, o1) and torch.equal(h2, h1)
    trace = gd_trace.read_trace(path)
    assert (trace.prep_solve == 2).all() and trace.overlapped == (sms > 64)
    monkeypatch.delenv("HORIZONSTREAM_GD_FUSED_OUTPUT")
    monkeypatch.delenv("HORIZONSTREAM_GD_OVERLAP")
    # fp32 and fp16 inputs: their transforms have no mma form (the values are tiled's, which are
    # also rows': what this shows is that mma changes nothing there)
    for dtype in (torch.float32, torch.float16):
        xs = _inputs(1, 300, 2, 64, 64, 1.0, dtype, seed=126)
        tiled = _outputs_and_grads(monkeypatch, xs, None, {"HORIZONSTREAM_GD_SOLVE": "tiled"})
        mma = _outputs_and_grads(monkeypatch, xs, None, {"HORIZONSTREAM_GD_SOLVE": "mma"})
        for a, b in zip(tiled, mma):
            assert torch.equal(a, b), dtype


def _prep16_args(names):
    """The template arguments (GRaw, kPrepared, kSlim) of every gd_prep16_kernel launch in
    `names`, the two flags as bools."""
    return [(a[0], _is_true(a[1]), _is_true(a[2])) for a in _template_args(names, "gd_prep16_kernel", 3)]


def _prep16_prepared(names):
    """The kPrepared template argument of every gd_prep16_kernel launch in `names`."""
    return {prepared for _, prepared, _ in _prep16_args(names)}


def _prep16_slims(names):
    """The kSlim template argument of every gd_prep16_kernel launch in `names`."""
    return {slim for _, _, slim in _prep16_args(names)}


# HORIZONSTREAM_GD_PREP16_BLOCKS=4 (opt-in): gd_prep16 in 56.6 KB and ≤ 128 registers (4 blocks per
# SM), the solve's level-2 X parked in Tinv's upper triangle: the mma solve's arithmetic at other
# addresses, so every output and gradient is the 3-block kernel's under HORIZONSTREAM_GD_SOLVE=mma,
# bit for bit (plain, resets, packed; overlapped fused; saved scratch, whose backward reads the
# copied Tinv with its upper triangle zeroed again; the release forward with a bf16 and with an
# fp32 raw gate, the slim prepared instantiations, beside the walk where the GPU has the SMs,
# traced); with 4 the solve must be auto or mma, and other values raise before the overlapped
# walk is launched (the calls after them run).
def test_prep16_four_blocks(monkeypatch, tmp_path):
    require_kernel("cuda")
    monkeypatch.delenv("HORIZONSTREAM_GD_PREP", raising=False)
    for xs, cu_in in _solve_cases(131):
        for env in SOLVE_ENVS:
            three, names3 = _cuda_kernels_run(
                lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_SOLVE": "mma", **env}))
            four, names4 = _cuda_kernels_run(
                lambda: _outputs_and_grads(monkeypatch, xs, cu_in, {"HORIZONSTREAM_GD_PREP16_BLOCKS": "4", **env}))
            assert _prep16_slims(names3) == {False} and _prep16_slims(names4) == {True}, (names3, names4)
            for i, (a, b) in enumerate(zip(three, four)):
                assert torch.equal(a, b), (i, env)
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "on")  # (the file's fixture pins it off)
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
    for g_dtype, seed in ((torch.bfloat16, 134), (torch.float32, 135)):
        raw = _raw_gate_inputs(1, 3000, 16, 64, 64, torch.bfloat16, g_dtype, seed=seed)
        monkeypatch.delenv("HORIZONSTREAM_GD_PREP16_BLOCKS", raising=False)
        monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", "mma")
        o0, h0_ = _release_forward(raw)
        monkeypatch.delenv("HORIZONSTREAM_GD_SOLVE")
        monkeypatch.setenv("HORIZONSTREAM_GD_PREP16_BLOCKS", "4")
        (o1, h1), names = _cuda_kernels_run(lambda: _release_forward(raw))
        assert torch.equal(o1, o0) and torch.equal(h1, h0_), g_dtype
        graw = "__nv_bfloat16" if g_dtype == torch.bfloat16 else "float"
        assert (graw, True, True) in _prep16_args(names), names
        path = tmp_path / f"trace_slim_{seed}.bin"
        monkeypatch.setenv("HORIZONSTREAM_GD_TRACE", str(path))
        o2, h2 = _release_forward(raw)
        monkeypatch.delenv("HORIZONSTREAM_GD_TRACE")
        assert torch.equal(o2, o0) and torch.equal(h2, h0_)
        trace = gd_trace.read_trace(path)
        assert (trace.prep_solve == 2).all() and trace.overlapped == (sms > 64), g_dtype
    for solve in ("rows", "tiled"):
        monkeypatch.setenv("HORIZONSTREAM_GD_SOLVE", solve)
        with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_PREP16_BLOCKS=4 takes the mma solve"):
            _release_forward(raw)
    monkeypatch.delenv("HORIZONSTREAM_GD_SOLVE")
    monkeypatch.setenv("HORIZONSTREAM_GD_PREP16_BLOCKS", "5")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_PREP16_BLOCKS must be 3 or 4, got '5'"):
        _release_forward(raw)
    monkeypatch.delenv("HORIZONSTREAM_GD_PREP16_BLOCKS")
    o3, h3 = _release_forward(raw)  # (the calls after the errors run)
    assert torch.isfinite(o3).all() and torch.isfinite(h3).all()


# HORIZONSTREAM_GD_FLAG_FENCE=block (opt-in): gd_prep16 orders its scratch before its ready flag by
# the barrier and thread 0's release alone. A wrong ordering would let the overlapped walk copy
# tiles before their stores land: so the release forward beside the walk (fused output, where the
# GPU has the SMs), a few times over, and an overlapped fused forward with gradients, each equal
# bit for bit to the default fences' values; traced (the flag phase recorded); a bad value raises
# before the overlapped walk is launched.
def test_flag_fence_block(monkeypatch, tmp_path):
    require_kernel("cuda")
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    monkeypatch.setenv("HORIZONSTREAM_GD_FUSED_OUTPUT", "on")  # (the file's fixture pins it off)
    monkeypatch.setenv("HORIZONSTREAM_GD_OVERLAP", "on")
    raw = _raw_gate_inputs(1, 5000, 16, 64, 64, torch.bfloat16, torch.bfloat16, seed=141)
    o0, h0_ = _release_forward(raw)
    monkeypatch.setenv("HORIZONSTREAM_GD_FLAG_FENCE", "block")
    for _ in range(3):
        o1, h1 = _release_forward(raw)
        assert torch.equal(o1, o0) and torch.equal(h1, h0_)
    path = tmp_path / "trace_fence.bin"
    monkeypatch.setenv("HORIZONSTREAM_GD_TRACE", str(path))
    o2, h2 = _release_forward(raw)
    monkeypatch.delenv("HORIZONSTREAM_GD_TRACE")
    assert torch.equal(o2, o0) and torch.equal(h2, h0_)
    trace = gd_trace.read_trace(path)
    assert trace.overlapped == (sms > 64) and (trace.prep[:, 3:] > 0).all()
    xs = _inputs(1, 2000, 16, 64, 64, 0.5, torch.bfloat16, seed=142)
    monkeypatch.setenv("HORIZONSTREAM_GD_FLAG_FENCE", "threads")
    want = _outputs_and_grads(monkeypatch, xs, None, {"HORIZONSTREAM_GD_SAVE_SCRATCH": "on"})
    monkeypatch.setenv("HORIZONSTREAM_GD_FLAG_FENCE", "block")
    got = _outputs_and_grads(monkeypatch, xs, None, {"HORIZONSTREAM_GD_SAVE_SCRATCH": "on"})
    for a, b in zip(want, got):
        assert torch.equal(a, b)
    monkeypatch.setenv("HORIZONSTREAM_GD_FLAG_FENCE", "none")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GD_FLAG_FENCE must be threads or block, got 'none'"):
        _release_forward(raw)
    monkeypatch.delenv("HORIZONSTREAM_GD_FLAG_FENCE")
    o3, h3 = _release_forward(raw)  # (the calls after the error run)
    assert torch.equal(o3, o0) and torch.equal(h3, h0_)
