"""CUDA kernels at fla's test shapes, against an fp64 reference (kernels.md §7).

Every case runs only on a GPU with this build's CUDA kernels and skips cleanly elsewhere.
Errors are ‖out − ref‖ / ‖ref‖ with the reference in fp64; outputs are allocated from a
NaN-poisoned cache, and every case draws fresh inputs.
"""
import pytest
import torch
import torch.nn.functional as F

import horizonstream_kernels as hk
from horizonstream_kernels.reference import chunk_gla_reference

from .conftest import poison_cuda_cache, require_kernel
from .gla_inputs import rel_err

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
]

FWD_TOL = {torch.float32: 1e-4, torch.bfloat16: 1e-2, torch.float16: 2e-3}
BWD_TOL = {torch.float32: 5e-4, torch.bfloat16: 2e-2, torch.float16: 5e-3}
GATES = {
    "mild": lambda x: F.logsigmoid(x) / 16,
    "logsigmoid": F.logsigmoid,
    "strong": lambda x: F.logsigmoid(x) * 8,
}

def _grad_errors(got, want, leaves64):
    """Errors of gradients (q, k, v, g[, h0]) against their fp64 counterparts: relative, except
    dg's, a reverse cumulative sum of q⊙dq − k⊙dk, which is measured against those terms."""
    terms = (leaves64[0] * want[0]).norm() + (leaves64[1] * want[1]).norm()
    return [float(((a.double() - b).norm() / terms).detach()) if i == 3 else rel_err(a, b)
            for i, (a, b) in enumerate(zip(got, want))]


CASES = (
    [(T, 64, "mild") for T in (1, 63, 300, 1000, 2048, 4096)]
    + [(300, 128, "logsigmoid"), (2048, 128, "mild"), (300, 256, "mild"), (1000, 256, "logsigmoid")]
    + [(1000, 64, "strong"), (300, 128, "strong")]
)


def _inputs(T, D, gate, dtype, seed, B=2, H=3):
    gen = torch.Generator(device="cuda").manual_seed(seed)
    q, k = (torch.randn(B, T, H, D, device="cuda", generator=gen) for _ in range(2))
    v = torch.randn(B, T, H, D, device="cuda", generator=gen)
    g = GATES[gate](torch.randn(B, T, H, D, device="cuda", generator=gen))
    h0 = torch.randn(B, H, D, D, device="cuda", generator=gen) * 0.1
    return [x.to(dtype) for x in (q, k, v)] + [g, h0]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("T,D,gate", CASES)
def test_forward_and_backward_at_fla_shapes(dtype, T, D, gate):
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(T, D, gate, dtype, seed=T * 7 + D)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g, h0)]
    poison_cuda_cache("cuda")
    o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], output_final_state=True)
    ro, rh = chunk_gla_reference(*leaves64[:4], initial_state=leaves64[4], output_final_state=True)
    assert torch.isfinite(o).all()
    assert rel_err(o, ro) < FWD_TOL[dtype] and rel_err(ht, rh) < FWD_TOL[dtype]
    do = torch.randn_like(ro)
    dht = torch.randn_like(rh)
    poison_cuda_cache("cuda")
    got = torch.autograd.grad((o.double() * do).sum() + (ht.double() * dht).sum(), leaves)
    want = torch.autograd.grad((ro * do).sum() + (rh * dht).sum(), leaves64)
    for name, err in zip("q k v g h0".split(), _grad_errors(got, want, leaves64)):
        assert err < BWD_TOL[dtype], (name, err)


# The token recurrence's block choices: HORIZONSTREAM_GLA_REC_GROUPS (key groups per block;
# 4: K ≤ 64 only; D = 40 leaves part of the 4 × 16 state rows of each thread outside K) and
# HORIZONSTREAM_GLA_REC=vec4 (16-byte state accesses: 4, 8 and 16 float4 rows per thread for
# D = 40/64, 100/128 and 256; D = 30 is not a multiple of 4, so the scalar kernel runs instead)
REC_CHOICES = [
    ("HORIZONSTREAM_GLA_REC_GROUPS", "8", 64),
    ("HORIZONSTREAM_GLA_REC_GROUPS", "4", 64),
    ("HORIZONSTREAM_GLA_REC_GROUPS", "4", 40),
    ("HORIZONSTREAM_GLA_REC", "vec4", 64),
    ("HORIZONSTREAM_GLA_REC", "vec4", 40),
    ("HORIZONSTREAM_GLA_REC", "vec4", 100),  # two column blocks, the second partial
    ("HORIZONSTREAM_GLA_REC", "vec4", 128),
    ("HORIZONSTREAM_GLA_REC", "vec4", 256),
    ("HORIZONSTREAM_GLA_REC", "vec4", 30),
]


@pytest.mark.parametrize("var,value,D", REC_CHOICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_recurrent_and_step_at_decode_shapes(monkeypatch, dtype, var, value, D):
    require_kernel("cuda")
    if var == "HORIZONSTREAM_GLA_REC_GROUPS":  # the groups are the scalar kernel's: gla_step too
        monkeypatch.setenv("HORIZONSTREAM_GLA_REC", "scalar")
    monkeypatch.setenv(var, value)
    q, k, v, g, h0 = _inputs(63, D, "logsigmoid", dtype, seed=5, B=4, H=16)
    o, ht = hk.fused_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = chunk_gla_reference(*(x.double() for x in (q, k, v, g)), initial_state=h0.double(),
                                 output_final_state=True)
    assert rel_err(o, ro) < FWD_TOL[dtype] and rel_err(ht, rh) < FWD_TOL[dtype]
    state = h0.clone()
    outs = [hk.gla_step(*(x[:, t : t + 1] for x in (q, k, v, g)), state) for t in range(63)]
    assert rel_err(torch.cat(outs, 1), ro) < FWD_TOL[dtype] and rel_err(state, rh) < FWD_TOL[dtype]


def test_bad_recurrence_groups_value_is_an_error(monkeypatch):
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(4, 64, "mild", torch.float32, seed=1)
    monkeypatch.setenv("HORIZONSTREAM_GLA_REC_GROUPS", "16")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_REC_GROUPS must be 8 or 4, got '16'"):
        hk.gla_step(q[:, :1], k[:, :1], v[:, :1], g[:, :1], h0.clone())
    monkeypatch.delenv("HORIZONSTREAM_GLA_REC_GROUPS")
    monkeypatch.setenv("HORIZONSTREAM_GLA_REC", "wide")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_REC must be auto, scalar or vec4, got 'wide'"):
        hk.gla_step(q[:, :1], k[:, :1], v[:, :1], g[:, :1], h0.clone())


def test_auto_recurrence_choice(monkeypatch):
    """auto (the default) runs gla_step on the vec4 kernel and fused_recurrent_gla on the
    scalar one: bit for bit the forced choices. The output's sum over keys runs in another
    order in the two kernels, so the step outputs tell them apart."""
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(5, 64, "logsigmoid", torch.float32, seed=13, B=4, H=6)
    steps, fused = {}, {}
    for value in ("auto", "scalar", "vec4"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_REC", value)
        state = h0.clone()
        steps[value] = hk.gla_step(q, k, v, g, state)
        fused[value] = hk.fused_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True)[0]
    assert not torch.equal(steps["scalar"], steps["vec4"])
    assert not torch.equal(fused["scalar"], fused["vec4"])
    assert torch.equal(steps["auto"], steps["vec4"])
    assert torch.equal(fused["auto"], fused["scalar"])


def test_vec4_recurrence_matches_the_scalar_one(monkeypatch):
    """The two recurrence kernels compute the same sums per state element (the output's sum
    over keys in another order): equal to fp32 rounding. A gla_step state that starts off the
    16-byte grid (a contiguous view at a 4-byte offset) takes the scalar kernel: same result."""
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(37, 64, "logsigmoid", torch.float32, seed=9, B=3, H=5)
    outs = {}
    for value in ("scalar", "vec4"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_REC", value)
        outs[value] = hk.fused_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    assert rel_err(outs["vec4"][0], outs["scalar"][0]) < 1e-5
    assert rel_err(outs["vec4"][1], outs["scalar"][1]) < 1e-5
    steps = {}
    for value in ("scalar", "vec4"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_REC", value)
        backing = torch.empty(h0.numel() + 1, device="cuda")
        state = backing[1:].view_as(h0)  # data_ptr 4 bytes past a 16-byte boundary
        state.copy_(h0)
        o = hk.gla_step(q[:, :1], k[:, :1], v[:, :1], g[:, :1], state)
        steps[value] = (o, state.clone())
    # bit for bit: the same (scalar) kernel ran for both
    assert torch.equal(steps["vec4"][0], steps["scalar"][0]) and torch.equal(steps["vec4"][1], steps["scalar"][1])


def test_long_single_sequence_fills_the_chunk_parallel_pass():
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(9000, 64, "mild", torch.bfloat16, seed=11, B=1, H=2)
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = chunk_gla_reference(*(x.double() for x in (q, k, v, g)), initial_state=h0.double(),
                                 output_final_state=True)
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16] and rel_err(ht, rh) < FWD_TOL[torch.bfloat16]


def test_deterministic_backward():
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(700, 64, "mild", torch.bfloat16, seed=3)
    results = []
    for _ in range(2):
        leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
        o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], output_final_state=True)
        results.append(torch.autograd.grad(o.float().sum() + ht.sum(), leaves))
    for a, b in zip(*results):
        assert torch.equal(a, b)


# Shapes of the bf16 tensor-core forward (HORIZONSTREAM_GLA_BF16=mma16, gla_mma16.cuh):
# one and several K / V tiles, partial tiles (K = 32, V = 96), a short last chunk, strong gates
# (chunks on the exact pairwise path), a bf16 gate, an initial state or none.
MMA16_CASES = [
    # (B, T, H, K, V, gate, gate in bf16, with h0)
    (2, 300, 3, 64, 64, "mild", False, True),
    (1, 1000, 2, 128, 128, "logsigmoid", True, True),
    (2, 129, 2, 32, 96, "mild", False, False),
    (1, 200, 2, 256, 64, "mild", True, True),
    (2, 1000, 3, 64, 64, "strong", False, True),
    (1, 300, 2, 128, 64, "strong", True, False),
    (3, 1, 2, 64, 64, "logsigmoid", False, True),
]


def _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed):
    """bf16 q, k, v, the gate (fp32, or bf16 when gate_bf16) and an fp32 initial state, drawn
    in that order from one generator."""
    gen = torch.Generator(device="cuda").manual_seed(seed)
    q, k = (torch.randn(B, T, H, K, device="cuda", generator=gen).bfloat16() for _ in range(2))
    v = torch.randn(B, T, H, V, device="cuda", generator=gen).bfloat16()
    g = GATES[gate](torch.randn(B, T, H, K, device="cuda", generator=gen))
    if gate_bf16:
        g = g.bfloat16()
    h0 = torch.randn(B, H, K, V, device="cuda", generator=gen) * 0.1
    return q, k, v, g, h0


@pytest.mark.parametrize("path", ["mma16", "tf32"])
@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", MMA16_CASES)
def test_bf16_forward_paths_against_fp64(monkeypatch, path, B, T, H, K, V, gate, gate_bf16, with_h0):
    """Both bf16 forwards (tensor-core bf16 tiles, and the TF32 kernels) against the fp64
    reference, with the output poisoned first."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", path)
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=B * T + K + V)
    h0 = h0 if with_h0 else None
    poison_cuda_cache("cuda")
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = chunk_gla_reference(*(x.double() for x in (q, k, v, g)),
                                 initial_state=None if h0 is None else h0.double(), output_final_state=True)
    assert torch.isfinite(o).all() and o.dtype == torch.bfloat16
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16], rel_err(o, ro)
    assert rel_err(ht, rh) < FWD_TOL[torch.bfloat16], rel_err(ht, rh)


@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", MMA16_CASES)
def test_fused_state_walk_against_fp64_and_the_scan(monkeypatch, B, T, H, K, V, gate, gate_bf16, with_h0):
    """HORIZONSTREAM_GLA_WALK=fused (the bf16 forward's state pass as one walking kernel)
    against the fp64 reference, and against the default scan: the same sums in another
    order, so equal up to fp32 rounding and the bf16 rounding of the entering states. The
    strong-gate cases have exact-path chunks (the flags come from the walk too). Outputs
    poisoned first."""
    require_kernel("cuda")
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=5 * B * T + K + V)
    h0 = h0 if with_h0 else None
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", "mma16")  # the walk is the bf16 kernels' pass
    # against the scan over fp32 chunk increments (the default's bf16 ones round each, ≈ 2⁻⁹:
    # test_bf16_state_deltas)
    monkeypatch.setenv("HORIZONSTREAM_GLA_FWD_DELTAS", "fp32")
    outs = {}
    for walk in ("scan", "fused"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_WALK", walk)
        poison_cuda_cache("cuda")
        outs[walk] = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = chunk_gla_reference(*(x.double() for x in (q, k, v, g)),
                                 initial_state=None if h0 is None else h0.double(), output_final_state=True)
    o, ht = outs["fused"]
    assert torch.isfinite(o).all() and o.dtype == torch.bfloat16
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16] and rel_err(ht, rh) < FWD_TOL[torch.bfloat16]
    assert rel_err(o, outs["scan"][0]) < 2e-3 and rel_err(ht, outs["scan"][1]) < 1e-5


def test_fused_state_walk_packed_sequences_and_bad_value(monkeypatch):
    """The walk per sequence of a cu_seqlens pack (1, 0, 17 and 5 chunks, the last partial;
    the empty sequence's final state is its initial one), with initial and final states per
    sequence, against the fp64 reference; then an unknown HORIZONSTREAM_GLA_WALK is an error,
    also for fp32 inputs, which never take the walk."""
    require_kernel("cuda")
    gen = torch.Generator(device="cuda").manual_seed(77)
    T, H, D = 64 + 1088 + 300, 2, 64
    q, k, v = (torch.randn(1, T, H, D, device="cuda", generator=gen).bfloat16() for _ in range(3))
    g = F.logsigmoid(torch.randn(1, T, H, D, device="cuda", generator=gen))
    cu = torch.tensor([0, 64, 64, 64 + 1088, T], device="cuda")
    h0 = torch.randn(4, H, D, D, device="cuda", generator=gen) * 0.1
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", "mma16")
    monkeypatch.setenv("HORIZONSTREAM_GLA_WALK", "fused")
    poison_cuda_cache("cuda")
    o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True, cu_seqlens=cu)
    ro, rh = chunk_gla_reference(*(x.double() for x in (q, k, v, g)), initial_state=h0.double(),
                                 output_final_state=True, cu_seqlens=cu)
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16] and rel_err(ht, rh) < FWD_TOL[torch.bfloat16]
    assert torch.equal(ht[1], h0[1])
    monkeypatch.setenv("HORIZONSTREAM_GLA_WALK", "serial")
    for dtype in (torch.bfloat16, torch.float32):
        with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_WALK must be auto, scan or fused, got 'serial'"):
            hk.chunk_gla(q.to(dtype), k.to(dtype), v.to(dtype), g)


def test_auto_state_walk_choice(monkeypatch):
    """HORIZONSTREAM_GLA_WALK=auto (the default) takes the walking kernel when the (sequence,
    head, state tile) triples are at least the GPU's SMs, else the scan: bit for bit the
    output of the named choice in each case."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", "mma16")
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    many = (max(1, -(-sms // 64)), 130, 16, 128, 128)  # B · 16 heads · 4 tiles ≥ SMs
    few = (1, 130, 2, 64, 64)                          # 2 triples
    for shape, named in ((many, "fused"), (few, "scan")):
        q, k, v, g, h0 = _bf16_inputs(*shape, "mild", False, seed=sum(shape))
        outs = {}
        for walk in ("auto", named, ""):
            monkeypatch.setenv("HORIZONSTREAM_GLA_WALK", walk)
            outs[walk] = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
        for a, b in zip(outs["auto"], outs[named]):
            assert torch.equal(a, b), (shape, named)
        for a, b in zip(outs["auto"], outs[""]):  # unset is auto
            assert torch.equal(a, b), shape


def test_auto_backward_choices(monkeypatch):
    """HORIZONSTREAM_GLA_BWD_STATES=auto (the default) takes walk16 when the (sequence, head,
    state tile) triples fill half the SMs, else split16; HORIZONSTREAM_GLA_BWD128=auto (the
    default) takes the 64-wide blocks stacked over the batch for K or V > 64, whose block
    problems then decide the state passes: bit for bit the named choices (and unset is auto)."""
    require_kernel("cuda")
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    many = (max(1, -(-sms // 32)), 130, 16, 64, 64)  # B · 16 heads ≥ SMs / 2
    few = (1, 130, 2, 64, 64)                          # 2 triples
    wide = (1, 130, 2, 128, 128)                       # 8 stacked heads: few
    for shape, named in ((many, ("walk16", "native")), (few, ("split16", "native")), (wide, ("split16", "batch"))):
        q, k, v, g, h0 = _bf16_inputs(*shape, "mild", False, seed=sum(shape) + 1)
        grads = {}
        for choice in (("auto", "auto"), named, ("", "")):
            monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", choice[0])
            monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", choice[1])
            leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
            o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], output_final_state=True)
            grads[choice] = torch.autograd.grad(o.float().sum() + ht.sum(), leaves)
        for a, b, c in zip(grads[("auto", "auto")], grads[named], grads[("", "")]):
            assert torch.equal(a, b) and torch.equal(a, c), (shape, named)


@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", [
    (1, 3000, 2, 64, 64, "mild", False, True),       # 47 chunks: the bf16 increments summed
    (2, 300, 3, 128, 48, "logsigmoid", True, True),  # several K tiles, a partial V tile
    (2, 129, 2, 32, 64, "strong", False, False),     # exact-path chunks, a partial chunk
])
def test_bf16_state_deltas(monkeypatch, B, T, H, K, V, gate, gate_bf16, with_h0):
    """HORIZONSTREAM_GLA_FWD_DELTAS=bf16 (and auto, the default): the forward's chunk increments ΔS in bf16 and the scan
    writing the entering states over them, against the fp64 reference (output and final
    state), beside the fp32 increments (another rounding: not bit for bit); a packed batch with
    an empty sequence; where the fused walk runs, and for fp32 inputs, the choice changes
    nothing; a bad value is an error."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_WALK", "scan")
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=11 * T + K + V)
    init = h0 if with_h0 else None
    ro, rh = chunk_gla_reference(q.double(), k.double(), v.double(), g.double(),
                                 initial_state=init.double() if with_h0 else None, output_final_state=True)
    outs = {}
    for deltas in ("fp32", "bf16"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_FWD_DELTAS", deltas)
        poison_cuda_cache("cuda")
        outs[deltas] = hk.chunk_gla(q, k, v, g, initial_state=init, output_final_state=True)
    o, ht = outs["bf16"]
    assert o.dtype == torch.bfloat16 and ht.dtype == torch.float32
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16] and rel_err(ht, rh) < FWD_TOL[torch.bfloat16]
    assert not torch.equal(ht, outs["fp32"][1])  # the bf16 increments were used
    for default in ("auto", ""):
        monkeypatch.setenv("HORIZONSTREAM_GLA_FWD_DELTAS", default)
        got = hk.chunk_gla(q, k, v, g, initial_state=init, output_final_state=True)
        assert torch.equal(got[0], o) and torch.equal(got[1], ht)
    monkeypatch.setenv("HORIZONSTREAM_GLA_FWD_DELTAS", "bf16")
    # a packed batch: an empty sequence, a partial chunk, per-sequence initial states
    cu = torch.tensor([0, 70, 70, min(T, 190)], device="cuda")
    x = [t[:1, : int(cu[-1])] for t in (q, k, v, g)]
    hp = torch.randn(3, H, K, V, device="cuda") * 0.1
    ro, rh = chunk_gla_reference(*(t.double() for t in x), initial_state=hp.double(), output_final_state=True,
                                 cu_seqlens=cu)
    o, ht = hk.chunk_gla(*x, initial_state=hp, output_final_state=True, cu_seqlens=cu)
    assert rel_err(o, ro) < FWD_TOL[torch.bfloat16] and rel_err(ht, rh) < FWD_TOL[torch.bfloat16]
    # the fused walk and fp32 inputs write no increments: bit for bit the fp32 choice
    for walk, inputs in (("fused", (q, k, v, g)), ("scan", (q.float(), k.float(), v.float(), g.float()))):
        monkeypatch.setenv("HORIZONSTREAM_GLA_WALK", walk)
        got = {}
        for deltas in ("fp32", "bf16"):
            monkeypatch.setenv("HORIZONSTREAM_GLA_FWD_DELTAS", deltas)
            got[deltas] = hk.chunk_gla(*inputs, initial_state=init, output_final_state=True)
        assert torch.equal(got["fp32"][0], got["bf16"][0]) and torch.equal(got["fp32"][1], got["bf16"][1])
    monkeypatch.setenv("HORIZONSTREAM_GLA_FWD_DELTAS", "fp16")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_FWD_DELTAS must be auto, fp32 or bf16, got 'fp16'"):
        hk.chunk_gla(q, k, v, g)


# partial tiles inside K, V ≤ 64 (the bf16 gradient kernel's masking), exact-path chunks
GRAD16_CASES = [
    (2, 129, 2, 32, 48, "mild", False, True),
    (1, 200, 2, 64, 40, "strong", True, False),
    (2, 70, 3, 16, 64, "logsigmoid", False, True),
]


# the backward reads HORIZONSTREAM_GLA_BWD16 and _BWD_STATES (not _BF16: it recomputes its
# states itself), so the forward runs its default here
@pytest.mark.parametrize("path,grad,states", [
    ("mma16", "tf32", "tf32"), ("mma16", "mma16", "tf32"), ("mma16", "mma16w", "tf32"),
    ("mma16", "mma16w", "split16"), ("mma16", "tf32", "split16"), ("mma16", "mma16w", "walk16"),
])
@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", MMA16_CASES[:6] + GRAD16_CASES)
def test_bf16_backward_paths_against_fp64(monkeypatch, path, grad, states, B, T, H, K, V, gate, gate_bf16,
                                          with_h0):
    """Gradients with the TF32 or (HORIZONSTREAM_GLA_BWD16=mma16 or its 8-warp mma16w, K, V ≤
    64; larger heads keep TF32) the bf16 chunk gradient kernels, and with the backward's state
    passes on TF32 or on the bf16 hi + lo split kernel (HORIZONSTREAM_GLA_BWD_STATES), against
    autograd of the fp64 reference, at the partial-tile and exact-path shapes."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", path)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD16", grad)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", states)
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=3 * B * T + K + V)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g, h0)]
    init, init64 = (leaves[4], leaves64[4]) if with_h0 else (None, None)
    o, ht = hk.chunk_gla(*leaves[:4], initial_state=init, output_final_state=True)
    ro, rh = chunk_gla_reference(*leaves64[:4], initial_state=init64, output_final_state=True)
    do, dht = torch.randn_like(ro), torch.randn_like(rh)
    poison_cuda_cache("cuda")
    n = 5 if with_h0 else 4
    got = torch.autograd.grad((o.double() * do).sum() + (ht.double() * dht).sum(), leaves[:n])
    want = torch.autograd.grad((ro * do).sum() + (rh * dht).sum(), leaves64[:n])
    for name, err in zip("q k v g h0".split(), _grad_errors(got, want, leaves64)):
        assert err < BWD_TOL[torch.bfloat16], (name, err)


def test_bf16_forward_varlen_and_misaligned_inputs(monkeypatch):
    """cu_seqlens (chunks cut per sequence) on the bf16 kernels, and inputs whose data is not
    16-byte aligned (a view one element into its storage), which take the TF32 kernels."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", "mma16")
    gen = torch.Generator(device="cuda").manual_seed(17)
    T, H, K = 500, 2, 64
    q, k, v = (torch.randn(1, T, H, K, device="cuda", generator=gen).bfloat16() for _ in range(3))
    g = F.logsigmoid(torch.randn(1, T, H, K, device="cuda", generator=gen))
    cu = torch.tensor([0, 70, 64 + 70, 400, 500], device="cuda")
    o, ht = hk.chunk_gla(q, k, v, g, cu_seqlens=cu, output_final_state=True)
    for n in range(4):
        a, b = int(cu[n]), int(cu[n + 1])
        ro, rh = chunk_gla_reference(*(x[:, a:b].double() for x in (q, k, v, g)), output_final_state=True)
        assert rel_err(o[:, a:b], ro) < FWD_TOL[torch.bfloat16]
        assert rel_err(ht[n : n + 1], rh) < FWD_TOL[torch.bfloat16]
    flat = torch.randn(T * H * K + 1, device="cuda", generator=gen).bfloat16()
    q_off = flat[1:].view(1, T, H, K)
    assert q_off.data_ptr() % 16 != 0
    o2, _ = hk.chunk_gla(q_off, k, v, g)
    ro2, _ = chunk_gla_reference(*(x.double() for x in (q_off, k, v, g)))
    assert rel_err(o2, ro2) < FWD_TOL[torch.bfloat16]


def test_bf16_forward_paths_agree_and_bad_choice_raises(monkeypatch):
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(777, 64, "logsigmoid", torch.bfloat16, seed=23)
    outs = []
    for path in ("mma16", "tf32"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", path)
        outs.append(hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True))
    assert rel_err(outs[0][0], outs[1][0]) < 1e-2 and rel_err(outs[0][1], outs[1][1]) < 1e-2
    monkeypatch.setenv("HORIZONSTREAM_GLA_BF16", "fast")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_BF16 must be mma16 or tf32, got 'fast'"):
        hk.chunk_gla(q, k, v, g)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_state_walk_lookahead_is_bit_for_bit(monkeypatch, dtype):
    """HORIZONSTREAM_GLA_SCAN only changes how many chunks' loads the state walks keep in
    flight, not the order of their FMAs: outputs, final state and every gradient equal the
    default's bit for bit. 777 tokens = 13 chunks (a partial round at 8, 16 and 32); the
    packed case has sequences of 1, 49 and 13 chunks. Then a bad value is an error."""
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(777, 64, "logsigmoid", dtype, seed=31)
    lens = [64, 4000 - 64 - 813, 813]
    packed = [x[:1].repeat(1, 6, 1, 1)[:, :4000] for x in (q, k, v, g)]
    cu = torch.tensor([0, lens[0], lens[0] + lens[1], 4000], device="cuda")
    h0p = torch.randn(3, 3, 64, 64, device="cuda") * 0.1
    gen = torch.Generator(device="cuda").manual_seed(5)
    results = {}
    for ahead in ("8", "16", "32"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_SCAN", ahead)
        got = []
        for xs, state, offsets in (((q, k, v, g), h0, None), (packed, h0p, cu)):
            leaves = [x.clone().requires_grad_() for x in (*xs, state)]
            o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], output_final_state=True,
                                 cu_seqlens=offsets)
            gen.manual_seed(7)
            do = torch.randn(o.shape, device="cuda", generator=gen).to(o.dtype)
            dht = torch.randn(ht.shape, device="cuda", generator=gen)
            grads = torch.autograd.grad((o.float() * do.float()).sum() + (ht * dht).sum(), leaves)
            got += [o.detach(), ht.detach(), *grads]
        results[ahead] = got
    for ahead in ("16", "32"):
        for i, (a, b) in enumerate(zip(results["8"], results[ahead])):
            assert torch.equal(a, b), (ahead, i)
    monkeypatch.setenv("HORIZONSTREAM_GLA_SCAN", "64")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_SCAN must be 8, 16 or 32, got '64'"):
        hk.chunk_gla(q, k, v, g)


def test_kept_chunk_plans_across_streams_and_graph_captures():
    """A dense batch's chunk table is written on the device once per (B, T) and kept
    (csrc/cuda/chunk_plan.h). A shape first seen inside a CUDA graph capture is not kept (the
    kernel that writes its table is a node of that graph); a kept table serves later eager
    calls on any stream and later captures. Every path gives the eager result bit for bit."""
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(1237, 64, "logsigmoid", torch.bfloat16, seed=43, B=3, H=2)  # a T no other test uses
    args = dict(initial_state=h0, output_final_state=True)
    hk.chunk_gla(q[:, :100], k[:, :100], v[:, :100], g[:, :100], **args)  # kernels loaded, outside any capture
    torch.cuda.synchronize()

    def captured():
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = hk.chunk_gla(q, k, v, g, **args)
        graph.replay()
        torch.cuda.synchronize()
        return [x.clone() for x in out]

    first_in_capture = captured()  # (B, T) not yet seen: built inside the capture, not kept
    eager = hk.chunk_gla(q, k, v, g, **args)  # built and kept
    other = torch.cuda.Stream()
    other.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(other):
        on_other = hk.chunk_gla(q, k, v, g, **args)  # the kept table, from another stream
    torch.cuda.current_stream().wait_stream(other)
    with_kept = captured()
    for got in (first_in_capture, on_other, with_kept):
        assert torch.equal(got[0], eager[0]) and torch.equal(got[1], eager[1])


@pytest.mark.parametrize("gate_dtype", [torch.bfloat16, torch.float16, torch.float64], ids=str)
def test_gate_gradient_comes_in_the_gates_dtype(gate_dtype):
    """dg is written in g's dtype by the backward's last kernel (fp64: converted after it).
    With fp32 q, k, v the kernels read any other gate dtype as fp32, so the gradient equals
    that of the same gate values given as fp32, rounded to g's dtype, bit for bit; the output
    is poisoned first."""
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(300, 64, "logsigmoid", torch.float32, seed=41)
    g_low = g.to(gate_dtype)
    do = torch.randn(q.shape[:3] + (v.shape[-1],), device="cuda")
    dgs = []
    for gate in (g_low.float(), g_low):
        leaf = gate.clone().requires_grad_()
        o, _ = hk.chunk_gla(q, k, v, leaf, initial_state=h0, output_final_state=True)
        poison_cuda_cache("cuda")
        (dg,) = torch.autograd.grad((o * do).sum(), [leaf])
        dgs.append(dg)
    assert dgs[1].dtype == gate_dtype and torch.isfinite(dgs[1]).all()
    assert torch.equal(dgs[1], dgs[0].to(gate_dtype))


@pytest.mark.parametrize("grad,states", [("mma16", "tf32"), ("mma16w", "tf32"), ("tf32", "tf32"),
                                         ("mma16w", "split16"), ("mma16w", "walk16")])
def test_bf16_gradient_kernels_at_the_longest_fla_shape(monkeypatch, grad, states):
    """dg is a reverse cumulative sum over the whole sequence, so T = 4096 is where operand
    rounding shows (benchmarks/emulate_gla_bwd_rounding.py; the plain-bf16 state passes put dg
    at 2.06e-2 here): the chunk gradient kernels and the split state passes against the fp64
    reference there, a varlen pack, and bitwise repeatability (no atomics)."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD16", grad)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", states)
    q, k, v, g, h0 = _inputs(4096, 64, "mild", torch.bfloat16, seed=4096 * 7 + 64)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g, h0)]
    o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], output_final_state=True)
    ro, rh = chunk_gla_reference(*leaves64[:4], initial_state=leaves64[4], output_final_state=True)
    do, dht = torch.randn_like(ro), torch.randn_like(rh)
    poison_cuda_cache("cuda")
    got = torch.autograd.grad((o.double() * do).sum() + (ht.double() * dht).sum(), leaves, retain_graph=True)
    again = torch.autograd.grad((o.double() * do).sum() + (ht.double() * dht).sum(), leaves)
    want = torch.autograd.grad((ro * do).sum() + (rh * dht).sum(), leaves64)
    for name, a, a2, err in zip("q k v g h0".split(), got, again, _grad_errors(got, want, leaves64)):
        assert torch.equal(a, a2), name
        assert err < BWD_TOL[torch.bfloat16], (name, err)
    # varlen: chunks cut per sequence, the suffix pass per sequence
    cu = torch.tensor([0, 100, 164, 1000], device="cuda")
    x = [t[:1, :1000].clone().requires_grad_() for t in (q, k, v, g)]
    x64 = [t.detach().double().requires_grad_() for t in x]
    o, _ = hk.chunk_gla(*x, cu_seqlens=cu)
    ro, _ = chunk_gla_reference(*x64, cu_seqlens=cu)
    do = torch.randn_like(ro)
    got = torch.autograd.grad((o.double() * do).sum(), x)
    want = torch.autograd.grad((ro * do).sum(), x64)
    for name, a, b in zip("q k v".split(), got, want):
        assert rel_err(a, b) < BWD_TOL[torch.bfloat16], name


def test_split_state_passes_track_the_tf32_ones(monkeypatch):
    """The split state passes (HORIZONSTREAM_GLA_BWD_STATES=split16, and walk16: the same products
    inside the walks) round the gated operand to ≈ 16 mantissa bits where TF32 keeps 10, so
    their gradients sit at least as close to the fp64 reference as the TF32 passes' do (K = V =
    128: several state tiles, the TF32 gradient kernel; a packed batch with an empty sequence);
    walk16 agrees with split16 up to summation order; fp32 inputs ignore the choice (bit for
    bit); a bad value is an error for every dtype. The native K = 128 backward (not the 64-wide
    blocks that auto takes)."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", "native")
    gen = torch.Generator(device="cuda").manual_seed(123)
    T, H, D = 700, 2, 128
    q, k, v = (torch.randn(1, T, H, D, device="cuda", generator=gen).bfloat16() for _ in range(3))
    g = F.logsigmoid(torch.randn(1, T, H, D, device="cuda", generator=gen))
    cu = torch.tensor([0, 65, 65, 500, T], device="cuda")
    h0 = torch.randn(4, H, D, D, device="cuda", generator=gen) * 0.1
    do = torch.randn(1, T, H, D, device="cuda", generator=gen)
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g, h0)]
    ro, _ = chunk_gla_reference(*leaves64[:4], initial_state=leaves64[4], cu_seqlens=cu)
    want = torch.autograd.grad((ro * do.double()).sum(), leaves64)
    errs, grads = {}, {}
    for states in ("tf32", "split16", "walk16"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", states)
        leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
        o, _ = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], cu_seqlens=cu)
        poison_cuda_cache("cuda")
        got = torch.autograd.grad((o.double() * do.double()).sum(), leaves)
        grads[states] = got
        errs[states] = _grad_errors(got, want, leaves64)
    for states in ("split16", "walk16"):
        for name, a, b in zip("q k v g h0".split(), errs["tf32"], errs[states]):
            assert b < BWD_TOL[torch.bfloat16], (states, name, b)
            assert b <= 1.25 * a + 1e-4, (states, name, a, b)
        assert errs["tf32"] != errs[states]  # the split passes ran (other roundings, other errors)
    # the walks fused with their products: the split passes' sums in another order
    for name, a, b in zip("q k v g h0".split(), grads["split16"], grads["walk16"]):
        assert rel_err(b, a) < 1e-3, name
    # (No check that the walks' sums differ from the scan's: run 15 had every gradient here bit
    # for bit equal between split16 and walk16. That walk16 ran shows in its timings.)
    x = [t.float().clone().requires_grad_() for t in (q, k, v)] + [g.clone().requires_grad_()]
    fp32 = {}
    for states in ("tf32", "split16", "walk16"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", states)
        o, _ = hk.chunk_gla(*x)
        fp32[states] = torch.autograd.grad((o * do).sum(), x)
    for states in ("split16", "walk16"):
        for a, b in zip(fp32["tf32"], fp32[states]):
            assert torch.equal(a, b), states
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", "bf16")
    for dtype in (torch.bfloat16, torch.float32):
        leaves = [t.to(dtype).clone().requires_grad_() for t in (q, k, v)] + [g]
        o, _ = hk.chunk_gla(*leaves)
        with pytest.raises(RuntimeError,
                           match="HORIZONSTREAM_GLA_BWD_STATES must be auto, tf32, split16 or walk16, got 'bf16'"):
            o.float().sum().backward()


BLOCK_CASES = [
    # (B, T, H, K, V, gate, gate in bf16, with h0): two tiles each way, one way, K = 256,
    # exact-path chunks, a partial last chunk
    (1, 1000, 2, 128, 128, "logsigmoid", True, True),
    (2, 300, 2, 128, 64, "strong", False, False),
    (2, 200, 3, 64, 128, "mild", False, True),
    (1, 200, 2, 256, 64, "mild", True, True),
]


@pytest.mark.parametrize("states", ["tf32", "split16", "walk16"])
@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", BLOCK_CASES)
def test_backward_by_64_wide_blocks(monkeypatch, states, B, T, H, K, V, gate, gate_bf16, with_h0):
    """HORIZONSTREAM_GLA_BWD128=blocks: the backward of K or V > 64 (bf16) as the K = V = 64
    problems of its state blocks stacked as heads, against autograd of the fp64 reference and
    against the native backward, with an initial state and the final state's gradient; then a
    packed batch, and fp32 inputs, which keep the native path (bit for bit)."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", states)
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=13 * T + K + 3 * V)
    n = 5 if with_h0 else 4
    leaves64 = [x.detach().double().requires_grad_() for x in (q, k, v, g, h0)]
    ro, rh = chunk_gla_reference(*leaves64[:4], initial_state=leaves64[4] if with_h0 else None,
                                 output_final_state=True)
    do, dht = torch.randn_like(ro), torch.randn_like(rh)
    want = torch.autograd.grad((ro * do).sum() + (rh * dht).sum(), leaves64[:n])
    got = {}
    for mode in ("native", "blocks"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", mode)
        leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
        o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4] if with_h0 else None, output_final_state=True)
        poison_cuda_cache("cuda")
        got[mode] = torch.autograd.grad((o.double() * do).sum() + (ht.double() * dht).sum(), leaves[:n])
    # the block path ran: at K or V > 64 the native one has another gradient kernel (TF32)
    assert not torch.equal(got["blocks"][0], got["native"][0])
    errs = _grad_errors(got["blocks"], want, leaves64)
    for name, a, b, err in zip("q k v g h0".split(), got["blocks"], got["native"], errs):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.isfinite(a).all(), name
        assert err < BWD_TOL[torch.bfloat16], (name, err)
    # a packed batch (an empty sequence, a partial chunk), per-sequence initial states
    cu = torch.tensor([0, 70, 70, min(T, 190)], device="cuda")
    x = [t[:1, : int(cu[-1])].clone() for t in (q, k, v, g)]
    hp = torch.randn(3, H, K, V, device="cuda") * 0.1
    x64 = [t.double().requires_grad_() for t in (*x, hp)]
    ro, _ = chunk_gla_reference(*x64[:4], initial_state=x64[4], cu_seqlens=cu)
    do = torch.randn_like(ro)
    want = torch.autograd.grad((ro * do).sum(), x64)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", "blocks")
    leaves = [t.clone().requires_grad_() for t in (*x, hp)]
    o, _ = hk.chunk_gla(*leaves[:4], initial_state=leaves[4], cu_seqlens=cu)
    got = torch.autograd.grad((o.double() * do).sum(), leaves)
    for name, a, w in zip("q k v g h0".split(), got, want):
        if name != "g":
            assert rel_err(a, w) < BWD_TOL[torch.bfloat16], name
    xf = [t.float().clone().requires_grad_() for t in x]
    fp32 = {}
    for mode in ("native", "blocks"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", mode)
        o, _ = hk.chunk_gla(*xf)
        fp32[mode] = torch.autograd.grad((o * do.float()).sum(), xf)
    for a, b in zip(fp32["native"], fp32["blocks"]):
        assert torch.equal(a, b)


@pytest.mark.parametrize("states", ["split16", "walk16"])
@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", BLOCK_CASES + [
    (1, 300, 2, 64, 192, "mild", False, True),        # three value blocks
    (1, 200, 1, 128, 256, "logsigmoid", True, False),  # 2 × 4 blocks
])
def test_backward_by_blocks_stacked_over_the_batch(monkeypatch, states, B, T, H, K, V, gate, gate_bf16, with_h0):
    """HORIZONSTREAM_GLA_BWD128=batch: the same block problems as `blocks`, stacked over the batch
    with q, k, g read in place (modulo B·T rows) instead of copied. Every block problem runs the
    same kernels on the same values, and with two blocks per fold the folds add the same two
    terms, so the gradients equal `blocks`' bit for bit (with more, the sums may be ordered
    otherwise: within 1e-3): dense with an initial state and the final state's gradient, then a
    packed batch (an empty sequence, a partial chunk). That `batch` ran shows in the peak memory
    of the backward, which lacks the stacked copies of q and k (V > 64). With the 4-warp
    gradient kernel, which cannot wrap rows, `batch` takes the copies: `blocks`' gradients."""
    require_kernel("cuda")
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD_STATES", states)
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=17 * T + K + 5 * V)
    n = 5 if with_h0 else 4
    gen = torch.Generator(device="cuda").manual_seed(3)
    do = torch.randn(B, T, H, V, device="cuda", generator=gen)
    dht = torch.randn(B, H, K, V, device="cuda", generator=gen)
    peaks = {}

    def grads(mode, xs, init, cu=None, dht_=None):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", mode)
        leaves = [x.clone().requires_grad_() for x in xs] + ([init.clone().requires_grad_()] if init is not None else [])
        o, ht = hk.chunk_gla(*leaves[:4], initial_state=leaves[4] if init is not None else None,
                             output_final_state=True, cu_seqlens=cu)
        loss = (o.float() * do[: o.shape[0], : o.shape[1]]).sum() + ((ht * dht_).sum() if dht_ is not None else 0)
        poison_cuda_cache("cuda")
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        out = torch.autograd.grad(loss, leaves)
        torch.cuda.synchronize()
        peaks[mode] = torch.cuda.max_memory_allocated() - base
        return out

    def same(a, b):
        assert a.dtype == b.dtype and a.shape == b.shape
        if max(K, V) // 64 <= 2:
            assert torch.equal(a, b)
        else:
            assert rel_err(a, b) < 1e-3

    init = h0 if with_h0 else None
    got = grads("batch", (q, k, v, g), init, dht_=dht)
    assert len(got) == n
    for a, b in zip(got, grads("blocks", (q, k, v, g), init, dht_=dht)):
        same(a, b)
    if V > 64:  # blocks copies q and k (V / 64 times each); batch reads them in place
        assert peaks["blocks"] - peaks["batch"] >= 2 * q.numel() * q.element_size(), peaks
    cu = torch.tensor([0, 70, 70, min(T, 190)], device="cuda")
    x = [t[:1, : int(cu[-1])].clone() for t in (q, k, v, g)]
    hp = torch.randn(3, H, K, V, device="cuda") * 0.1
    for a, b in zip(grads("batch", x, hp, cu), grads("blocks", x, hp, cu)):
        same(a, b)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD16", "mma16")
    for a, b in zip(grads("batch", x, hp, cu), grads("blocks", x, hp, cu)):
        assert torch.equal(a, b)


def test_bad_block_backward_choice_raises(monkeypatch):
    require_kernel("cuda")
    q, k, v, g, _ = _inputs(64, 128, "mild", torch.bfloat16, seed=2)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g)]
    o, _ = hk.chunk_gla(*leaves)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD128", "tiles")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_BWD128 must be auto, native, blocks or batch, got 'tiles'"):
        o.float().sum().backward()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=str)
def test_bad_gradient_kernel_choice_raises(monkeypatch, dtype):
    require_kernel("cuda")
    q, k, v, g, _ = _inputs(64, 64, "mild", dtype, seed=1)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g)]
    o, _ = hk.chunk_gla(*leaves)
    monkeypatch.setenv("HORIZONSTREAM_GLA_BWD16", "fast")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_GLA_BWD16 must be mma16w, mma16 or tf32, got 'fast'"):
        o.float().sum().backward()


@pytest.mark.parametrize("B,T,H,K,V,gate,gate_bf16,with_h0", GRAD16_CASES + [
    (2, 1000, 3, 64, 64, "strong", False, True),   # exact-path chunks among factorised ones
    (1, 4096, 2, 64, 64, "mild", True, True),
])
def test_wide_gradient_kernel_matches_the_four_warp_one(monkeypatch, B, T, H, K, V, gate, gate_bf16, with_h0):
    """The 8-warp chunk gradient kernel (HORIZONSTREAM_GLA_BWD16=mma16w) does each product of
    the 4-warp one in the same order per element: dq, dk, dv and the initial state's gradient
    equal bit for bit; dg's in-chunk reverse sum goes by 8-row pieces instead of 16, so it
    agrees to fp32 rounding. Also a varlen pack whose chunks are cut per sequence."""
    require_kernel("cuda")
    q, k, v, g, h0 = _bf16_inputs(B, T, H, K, V, gate, gate_bf16, seed=11 * T + K + V)
    do = torch.randn(B, T, H, V, device="cuda").bfloat16()
    grads = {}
    for grad in ("mma16", "mma16w"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD16", grad)
        leaves = [x.clone().requires_grad_() for x in (q, k, v, g)] + ([h0.clone().requires_grad_()] if with_h0 else [])
        o, _ = hk.chunk_gla(*leaves[:4], initial_state=leaves[4] if with_h0 else None)
        poison_cuda_cache("cuda")
        grads[grad] = torch.autograd.grad((o.float() * do.float()).sum(), leaves)
    for name, a, b in zip("q k v g h0".split(), grads["mma16"], grads["mma16w"]):
        assert torch.isfinite(b).all(), name
        if name == "g":  # in the gate's dtype: a bf16 dg may land one bf16 step apart
            scale = float(a.float().abs().max()) + 1e-30
            rtol = 8e-3 if g.dtype == torch.bfloat16 else 1e-6 * max(1, T // 64)
            torch.testing.assert_close(b.float(), a.float(), rtol=rtol, atol=1e-5 * scale)
        else:
            assert torch.equal(a, b), name
    cu = torch.tensor([0, 37, 37, min(T, 100), min(T, 300)], device="cuda")
    x = [t[:1, : int(cu[-1])].clone() for t in (q, k, v, g)]
    dox = do[:1, : int(cu[-1])]
    packed = {}
    for grad in ("mma16", "mma16w"):
        monkeypatch.setenv("HORIZONSTREAM_GLA_BWD16", grad)
        leaves = [t.clone().requires_grad_() for t in x]
        o, _ = hk.chunk_gla(*leaves, cu_seqlens=cu)
        packed[grad] = torch.autograd.grad((o.float() * dox.float()).sum(), leaves)
    for name, a, b in zip("q k v".split(), packed["mma16"][:3], packed["mma16w"][:3]):
        assert torch.equal(a, b), name
