"""CUDA local_attention / rope3d against the fp64 dense-mask reference (kernels.md §3–§4, §7).

Every case needs a GPU and this build's CUDA kernels, and skips cleanly elsewhere. Errors are
‖out − ref‖ / ‖ref‖ with the reference in fp64 on the same inputs; outputs come from a
NaN-poisoned allocator cache (an element the kernel forgets to write shows up), and every case
draws its own inputs.

Tolerances follow the kernel's arithmetic (csrc/cuda/local_attention.cuh): bf16/fp16 operands
on tensor cores with fp32 accumulation; fp32 inputs as bf16 hi/lo pairs with three products
(hi·hi + hi·lo + lo·hi). A CPU emulation of that rounding at F=4 × P=300, D=64 gave relative
errors of 6.4e-6 (fp32), 3.3e-3 (bf16) and 4.1e-4 (fp16).
"""
import math

import pytest
import torch

import horizonstream_kernels as hk
from horizonstream_kernels.reference import reference_local_attention, rope3d_reference

from .conftest import poison_cuda_cache
from .gla_inputs import rel_err

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
]

DTYPES = [torch.float32, torch.bfloat16, torch.float16]
FWD_TOL = {torch.float32: 2e-5, torch.bfloat16: 1.5e-2, torch.float16: 2e-3}
BWD_TOL = {torch.float32: 1e-4, torch.bfloat16: 3e-2, torch.float16: 5e-3}


def require_cuda_kernel():
    if not hk._extension.has_kernel("horizonstream::local_attention_fwd", "CUDA"):
        pytest.skip("this build has no CUDA kernel for local_attention")


def frames_from_counts(counts, first=0):
    return (torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts)) + first).int().cuda()


def positions(frames, gen, side=40):
    n = frames.numel()
    y = torch.randint(0, side, (n,), generator=gen)
    x = torch.randint(0, side, (n,), generator=gen)
    p = torch.stack([frames.cpu().long() + 1, y, x], 1)
    p[torch.rand(n, generator=gen) < 0.1] = 0  # readout tokens at (0, 0, 0)
    return p.int().cuda()


def make_case(B, H, D, q_counts, k_counts, dtype, seed, *, rope=True, sections=None, gate="rows",
              q_first=0):
    gen = torch.Generator().manual_seed(seed)
    Nq, Nk = sum(q_counts), sum(k_counts)

    def rnd(*shape):
        return torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype=dtype, device="cuda")

    q, k, v = rnd(B, Nq, H, D), rnd(B, Nk, H, D), rnd(B, Nk, H, D)
    kw = dict(q_frame=frames_from_counts(q_counts, q_first), k_frame=frames_from_counts(k_counts))
    if rope:
        kw.update(q_pos=positions(kw["q_frame"], gen), k_pos=positions(kw["k_frame"], gen))
        if sections is None:
            third = D // 3
            sections = (third, third, D - 2 * third) if D != 64 else (21, 21, 22)
        kw["rope_sections"] = sections
    if gate == "rows":
        kw["head_gate"] = torch.rand(B, Nq, H, generator=gen, dtype=torch.float64).to(dtype=dtype, device="cuda")
    elif gate == "heads":
        kw["head_gate"] = torch.rand(B, H, generator=gen, dtype=torch.float64).to(dtype=dtype, device="cuda")
    return q, k, v, kw


def reference(q, k, v, window, kw, scale=None):
    kw64 = {n: (x.double() if n == "head_gate" else x) for n, x in kw.items()}
    return reference_local_attention(q.double(), k.double(), v.double(), window=window, scale=scale, **kw64)


def check_forward(q, k, v, window, kw, dtype, scale=None):
    poison_cuda_cache("cuda")
    o = hk.local_attention(q, k, v, window=window, scale=scale, **kw)
    r = reference(q, k, v, window, kw, scale)
    assert o.shape == q.shape and o.dtype == q.dtype
    assert torch.isfinite(o).all()
    err = rel_err(o, r)
    assert err < FWD_TOL[dtype], err
    return o


def check_backward(q, k, v, window, kw, dtype, scale=None):
    kw = dict(kw)
    gate = kw.pop("head_gate", None)
    tensors = [q, k, v] + ([gate] if gate is not None else [])
    names = ["q", "k", "v", "head_gate"][: len(tensors)]
    leaves = [x.clone().requires_grad_() for x in tensors]
    leaves64 = [x.detach().double().requires_grad_() for x in tensors]
    gen = torch.Generator(device="cuda").manual_seed(q.shape[1] * 31 + q.shape[3])
    do = torch.randn(q.shape, generator=gen, dtype=torch.float64, device="cuda")
    poison_cuda_cache("cuda")
    o = hk.local_attention(*leaves[:3], window=window, scale=scale, head_gate=leaves[3] if gate is not None else None, **kw)
    got = torch.autograd.grad((o.double() * do).sum(), leaves)
    r = reference_local_attention(*leaves64[:3], window=window, scale=scale,
                                  head_gate=leaves64[3] if gate is not None else None, **kw)
    want = torch.autograd.grad((r * do).sum(), leaves64)
    for name, a, b, x in zip(names, got, want, tensors):
        assert a.dtype == x.dtype and a.shape == x.shape, name
        assert torch.isfinite(a).all(), name
        if float(b.norm()) == 0.0:
            assert float(a.abs().max()) == 0.0, name
            continue
        err = rel_err(a, b)
        assert err < BWD_TOL[dtype], (name, err)


# (B, H, D, frame sizes, window, rope, gate): uneven frames, partial tiles, frames longer and
# shorter than a tile, padded head dims (24, 7 → 64; 96 → 128), both gate shapes.
FLAT_CASES = [
    (2, 3, 64, [37, 64, 1, 90, 128, 5], 2, True, "rows"),
    (1, 2, 64, [200, 200, 200], 3, True, "heads"),
    (2, 2, 128, [70, 130, 64, 3], 2, True, "rows"),
    (1, 3, 128, [300, 300], 1, False, None),
    (2, 2, 24, [33, 17, 80], 4, True, "heads"),
    (1, 2, 7, [10, 0, 20, 9], 2, False, "rows"),
    (1, 2, 96, [65, 63, 129], 3, True, None),
    (3, 1, 64, [1] * 40, 5, True, "rows"),
]


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("case", FLAT_CASES, ids=lambda c: f"B{c[0]}H{c[1]}D{c[2]}W{c[4]}")
def test_flat_forward_and_backward(dtype, case):
    require_cuda_kernel()
    B, H, D, counts, window, rope, gate = case
    q, k, v, kw = make_case(B, H, D, counts, counts, dtype, seed=sum(counts) + D, rope=rope, gate=gate)
    check_forward(q, k, v, window, kw, dtype)
    check_backward(q, k, v, window, kw, dtype)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("D", [64, 128])
def test_streaming_layout(dtype, D):
    """Queries of the newest frame against a cache of the last W frames (keys unrotated, with
    positions): against the reference, and equal to the matching rows of the flat call."""
    require_cuda_kernel()
    F, P, W, H = 7, 150, 4, 3
    q, k, v, kw = make_case(1, H, D, [P] * F, [P] * F, dtype, seed=D + 1)
    qs, ks = slice((F - 1) * P, F * P), slice((F - W) * P, F * P)
    skw = dict(q_frame=kw["q_frame"][qs], k_frame=kw["k_frame"][ks], q_pos=kw["q_pos"][qs],
               k_pos=kw["k_pos"][ks], rope_sections=kw["rope_sections"], head_gate=kw["head_gate"][:, qs])
    sq, sk, sv = q[:, qs].contiguous(), k[:, ks].contiguous(), v[:, ks].contiguous()
    stream = check_forward(sq, sk, sv, W, skw, dtype)
    flat = hk.local_attention(q, k, v, window=W, **kw)
    assert rel_err(stream, flat[:, qs]) < FWD_TOL[dtype]
    check_backward(sq, sk, sv, W, skw, dtype)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("D,fwd128", [(64, None), (128, "m2"), (96, "m2"), (128, "w8"), (96, "w8"), (128, "r64")])
def test_training_block_size(dtype, D, fwd128, monkeypatch):
    """Enough query blocks for the forward's 128-row blocks (chosen when B·H·⌈Nq/128⌉ fills
    two blocks per SM): 4 warps × 32 rows at the model's head dim; at Dpad = 128 each kernel
    that HORIZONSTREAM_LA_FWD128 can pick (m2: 4 warps × 32 rows in 32-key softmax steps,
    w8: 8 warps × 16 rows, r64: 64-row blocks)."""
    require_cuda_kernel()
    if fwd128 is not None:
        monkeypatch.setenv("HORIZONSTREAM_LA_FWD128", fwd128)
    sms = torch.cuda.get_device_properties(0).multi_processor_count
    counts = [261] * 6
    H = math.ceil(2 * sms / math.ceil(sum(counts) / 128)) + 1
    q, k, v, kw = make_case(1, H, D, counts, counts, dtype, seed=5 + D, gate="heads" if D == 64 else "rows")
    check_forward(q, k, v, 3, kw, dtype)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("case", [c for c in FLAT_CASES if c[2] <= 64], ids=lambda c: f"B{c[0]}H{c[1]}D{c[2]}W{c[4]}")
def test_fused_backward_128_key_blocks(dtype, case, monkeypatch):
    """HORIZONSTREAM_LA_BWD_KEYS=128: the fused backward in 128-key blocks of 8 warps (Dpad
    = 64), against the fp64 reference, partial key blocks and every gate shape included."""
    require_cuda_kernel()
    monkeypatch.setenv("HORIZONSTREAM_LA_BWD_KEYS", "128")
    B, H, D, counts, window, rope, gate = case
    q, k, v, kw = make_case(B, H, D, counts, counts, dtype, seed=sum(counts) + D + 7, rope=rope, gate=gate)
    check_backward(q, k, v, window, kw, dtype)


def test_fused_backward_128_key_blocks_streaming(monkeypatch):
    require_cuda_kernel()
    monkeypatch.setenv("HORIZONSTREAM_LA_BWD_KEYS", "128")
    F, P, W, H = 7, 150, 4, 3
    q, k, v, kw = make_case(1, H, 64, [P] * F, [P] * F, torch.bfloat16, seed=11)
    qs, ks = slice((F - 1) * P, F * P), slice((F - W) * P, F * P)
    skw = dict(q_frame=kw["q_frame"][qs], k_frame=kw["k_frame"][ks], q_pos=kw["q_pos"][qs],
               k_pos=kw["k_pos"][ks], rope_sections=kw["rope_sections"], head_gate=kw["head_gate"][:, qs])
    check_backward(q[:, qs].contiguous(), k[:, ks].contiguous(), v[:, ks].contiguous(), W, skw, torch.bfloat16)


@pytest.mark.parametrize("D", [64, 128])
def test_bad_bwd_keys_choice_is_an_error(monkeypatch, D):
    """Refused on every call, also where 128-key blocks do not apply (Dpad = 128)."""
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 2, D, [70, 70], [70, 70], torch.bfloat16, seed=1)
    leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    o = hk.local_attention(*leaves, window=2, **kw)
    monkeypatch.setenv("HORIZONSTREAM_LA_BWD_KEYS", "96")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_LA_BWD_KEYS must be 64 or 128, got '96'"):
        o.sum().backward()


@pytest.mark.parametrize("D", [64, 128])
def test_bad_fwd128_choice_is_an_error(monkeypatch, D):
    """Refused on every call, also where the choice does not apply (Dpad = 64)."""
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 2, D, [70, 70], [70, 70], torch.bfloat16, seed=1)
    monkeypatch.setenv("HORIZONSTREAM_LA_FWD128", "fast")
    with pytest.raises(RuntimeError, match="HORIZONSTREAM_LA_FWD128 must be m2, w8 or r64, got 'fast'"):
        hk.local_attention(q, k, v, window=2, **kw)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("scale", [-0.2, 0.0, 0.3])
def test_scale_sign_and_zero(dtype, scale):
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 2, 64, [50, 70, 40], [50, 70, 40], dtype, seed=3)
    check_forward(q, k, v, 2, kw, dtype, scale=scale)
    check_backward(q, k, v, 2, kw, dtype, scale=scale)


def test_fully_masked_rows_and_empty_keys():
    require_cuda_kernel()
    # queries of frames 5..6 against keys of frames 0..1 with window 2: nothing visible
    q, k, v, kw = make_case(1, 2, 64, [3, 70], [65, 5], torch.bfloat16, seed=1, q_first=5, rope=False)
    poison_cuda_cache("cuda")
    o = hk.local_attention(q, k, v, window=2, **kw)
    assert torch.equal(o, torch.zeros_like(o))
    leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    grads = torch.autograd.grad(hk.local_attention(*leaves, window=2, **kw).float().sum(), leaves)
    assert all(torch.isfinite(g).all() and float(g.abs().sum()) == 0.0 for g in grads)
    _, lse = torch.ops.horizonstream.local_attention_fwd(
        q, k, v, kw["q_frame"], kw["k_frame"], 2, None, None, [21, 21, 22], 100.0, None, 0.125)
    assert torch.isneginf(lse).all()
    # no keys at all
    o = hk.local_attention(q, k[:, :0], v[:, :0], window=2, q_frame=kw["q_frame"], k_frame=kw["k_frame"][:0])
    assert torch.equal(o, torch.zeros_like(o))


def test_partially_masked_query_block():
    """A query block whose first rows see nothing while later rows do (online softmax must
    start from −inf rows without NaN)."""
    require_cuda_kernel()
    # query frames −1, 0, 1 against key frames 0, 1 with window 1: the block's first 40 rows
    # see nothing, the rest see one frame each
    q, k, v, kw = make_case(1, 2, 64, [40, 40, 40], [100, 60], torch.float32, seed=8, q_first=-1)
    check_forward(q, k, v, 1, kw, torch.float32)
    check_backward(q, k, v, 1, kw, torch.float32)


def test_non_contiguous_inputs():
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 3, 64, [80, 90], [80, 90], torch.bfloat16, seed=4)
    qt, kt, vt = (x.transpose(1, 2).contiguous().transpose(1, 2) for x in (q, k, v))
    assert not qt.is_contiguous()
    torch.testing.assert_close(hk.local_attention(qt, kt, vt, window=2, **kw),
                               hk.local_attention(q, k, v, window=2, **kw), rtol=0, atol=0)


@pytest.fixture
def deterministic():
    # warn_only: the fp64 reference's cuBLAS products would raise otherwise; our op reads
    # the flag either way
    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
    torch.use_deterministic_algorithms(True, warn_only=True)
    yield
    torch.use_deterministic_algorithms(before[0], warn_only=before[1])


def test_deterministic_backward(deterministic):
    """Under torch.use_deterministic_algorithms(True) the backward is the two-kernel form
    without atomics: bit-identical from run to run."""
    require_cuda_kernel()
    q, k, v, kw = make_case(2, 2, 64, [120, 130, 90], [120, 130, 90], torch.bfloat16, seed=6, gate="heads")
    gate = kw.pop("head_gate")
    results = []
    for _ in range(2):
        leaves = [x.clone().requires_grad_() for x in (q, k, v, gate)]
        o = hk.local_attention(*leaves[:3], window=2, head_gate=leaves[3], **kw)
        results.append(torch.autograd.grad(o.float().sum(), leaves))
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
@pytest.mark.parametrize("case", FLAT_CASES[:4] + FLAT_CASES[6:7], ids=lambda c: f"B{c[0]}H{c[1]}D{c[2]}W{c[4]}")
def test_deterministic_backward_against_reference(deterministic, dtype, case):
    """The deterministic two-kernel backward (bf16/fp16 run the fused one by default, which
    the other tests cover) against the fp64 reference."""
    require_cuda_kernel()
    B, H, D, counts, window, rope, gate = case
    q, k, v, kw = make_case(B, H, D, counts, counts, dtype, seed=sum(counts) + D + 1, rope=rope, gate=gate)
    check_backward(q, k, v, window, kw, dtype)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=str)
def test_fused_backward_zero_and_tiny_gates(dtype):
    """The fused backward forms d head_gate from P and dP, not from o / gate: rows whose gate
    is 0 or tiny still get the exact gradient."""
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 2, 64, [90, 70, 100], [90, 70, 100], dtype, seed=12)
    gate = kw["head_gate"]
    gate[:, ::3] = 0
    gate[:, 1::7] = 1e-4
    check_backward(q, k, v, 2, kw, dtype)


def test_fused_backward_agrees_with_deterministic():
    require_cuda_kernel()
    q, k, v, kw = make_case(2, 3, 64, [130, 61, 200], [130, 61, 200], torch.bfloat16, seed=13)
    gate = kw.pop("head_gate")

    def grads():
        leaves = [x.clone().requires_grad_() for x in (q, k, v, gate)]
        o = hk.local_attention(*leaves[:3], window=2, head_gate=leaves[3], **kw)
        return torch.autograd.grad(o.float().square().sum(), leaves)

    fused = grads()
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        exact = grads()
    finally:
        torch.use_deterministic_algorithms(before)
    assert not all(torch.equal(a, b) for a, b in zip(fused, exact))  # two different kernels ran
    for a, b in zip(fused, exact):
        assert rel_err(a, b) < 1e-2


@pytest.mark.parametrize("dtype", DTYPES + [torch.float64], ids=str)
def test_rope3d_cuda(dtype):
    require_cuda_kernel()
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, 77, 3, 64, generator=gen, dtype=torch.float64).to(dtype=dtype, device="cuda")
    pos = torch.randint(0, 60, (77, 3), generator=gen).int().cuda()
    pos[0] = 0
    y = hk.rope3d(x, pos)
    tol = {torch.float64: 1e-12, torch.float32: 1e-6, torch.bfloat16: 8e-3, torch.float16: 1e-3}[dtype]
    assert y.dtype == dtype and rel_err(y, rope3d_reference(x.double(), pos)) < tol
    assert torch.equal(y[:, 0], x[:, 0])
    back = torch.ops.horizonstream.rope3d(y.double().to(dtype), pos, [21, 21, 22], 100.0, True)
    assert rel_err(back, x.double()) < 3 * tol


def test_cuda_limits_are_clear_errors():
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 1, 64, [4], [4], torch.float32, seed=0)
    with pytest.raises(TypeError, match="fp32, bf16 or fp16"):
        hk.local_attention(q.double(), k.double(), v.double(), window=1, **{**kw, "head_gate": None})
    q2, k2, v2, kw2 = make_case(1, 1, 160, [4], [4], torch.float32, seed=0, rope=False)
    with pytest.raises(ValueError, match="D <= 128"):
        hk.local_attention(q2, k2, v2, window=1, **kw2)
    # the reference path still runs them on the GPU
    hk.local_attention(q2, k2, v2, window=1, backend="reference", **kw2)


def test_opcheck_and_compile_cuda():
    require_cuda_kernel()
    q, k, v, kw = make_case(1, 2, 64, [40, 30, 50], [40, 30, 50], torch.bfloat16, seed=4)
    op = torch.ops.horizonstream.local_attention_fwd
    args = (q, k, v, kw["q_frame"], kw["k_frame"], 2, kw["q_pos"], kw["k_pos"], [21, 21, 22], 100.0,
            kw["head_gate"], 0.125)
    torch.library.opcheck(op, args)
    o, lse = op(*args)
    torch.library.opcheck(torch.ops.horizonstream.local_attention_bwd, (torch.randn_like(o), q, k, v, o, lse) + args[3:])
    torch.library.opcheck(torch.ops.horizonstream.rope3d, (q, kw["q_pos"], [21, 21, 22], 100.0, False))
    rest = {n: x for n, x in kw.items() if n != "head_gate"}
    f = torch.compile(lambda q, k, v, g: hk.local_attention(q, k, v, window=2, head_gate=g, **rest), fullgraph=True)
    leaves = [x.clone().requires_grad_() for x in (q, k, v, kw["head_gate"])]
    out = f(*leaves)
    torch.testing.assert_close(out, hk.local_attention(q, k, v, window=2, **kw))
    out.float().sum().backward()
    assert all(x.grad is not None for x in leaves)


@pytest.mark.slow
@pytest.mark.parametrize("shape,fwd128", [((21, 1374, 10, 16, 64), None), ((16, 1024, 4, 16, 128), None),
                                          ((16, 1024, 4, 16, 128), "r64")],
                         ids=["F21P1374W10", "F16P1024W4D128", "F16P1024W4D128-r64"])
def test_benchmark_shapes_forward(shape, fwd128, monkeypatch):
    """The benchmark's training shapes (bf16), forward only, against an fp64 reference
    computed one query frame at a time (the dense mask would not fit)."""
    require_cuda_kernel()
    if fwd128 is not None:
        monkeypatch.setenv("HORIZONSTREAM_LA_FWD128", fwd128)
    F, P, W, H, D = shape
    q, k, v, kw = make_case(1, H, D, [P] * F, [P] * F, torch.bfloat16, seed=9, gate="heads")
    o = hk.local_attention(q, k, v, window=W, **kw)
    errs = []
    for f in (0, W - 1, F - 1):
        qs, ks = slice(f * P, (f + 1) * P), slice(max(0, f - W + 1) * P, (f + 1) * P)
        r = reference_local_attention(
            q[:, qs].double(), k[:, ks].double(), v[:, ks].double(), q_frame=kw["q_frame"][qs],
            k_frame=kw["k_frame"][ks], window=W, q_pos=kw["q_pos"][qs], k_pos=kw["k_pos"][ks],
            rope_sections=kw["rope_sections"], head_gate=kw["head_gate"].double())
        errs.append(rel_err(o[:, qs], r))
    assert max(errs) < FWD_TOL[torch.bfloat16], errs
