"""local_attention and rope3d against the dense-mask reference (kernels.md §3–§4)."""
import pytest
import torch
from hypothesis import given, strategies as st

import horizonstream_kernels as hk
from horizonstream_kernels.reference import (
    local_attention_mask,
    reference_local_attention,
    rope3d_reference,
)

from .conftest import DEVICES, exact_dtype_and_tol, poison_cuda_cache, require_kernel
from .gla_inputs import rel_err

TOL = {torch.float32: 1e-5, torch.bfloat16: 2e-2, torch.float16: 3e-3}
# CUDA fp32 runs on bf16 tensor cores as hi/lo pairs (three products): ~6e-6 relative error
# in a CPU emulation of its rounding, so 1e-5 would leave too little margin.
CUDA_TOL = {**TOL, torch.float32: 2e-5}


def require_attention_kernel(device):
    if device == "cuda" and not hk._extension.has_kernel("horizonstream::local_attention_fwd", "CUDA"):
        pytest.skip("this build has no CUDA kernel for local_attention")


def frames_from_counts(counts, device):
    return torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts)).int().to(device)


def make_case(B, H, D, q_counts, k_counts, *, dtype, device, seed, rope=True, sections=None,
              gate="rows", q_first_frame=0):
    gen = torch.Generator().manual_seed(seed)
    Nq, Nk = sum(q_counts), sum(k_counts)

    def rnd(*shape):
        return torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype=dtype, device=device)

    q, k, v = rnd(B, Nq, H, D), rnd(B, Nk, H, D), rnd(B, Nk, H, D)
    q_frame = frames_from_counts(q_counts, device) + q_first_frame
    k_frame = frames_from_counts(k_counts, device)
    kw = dict(q_frame=q_frame, k_frame=k_frame)
    if rope:
        def positions(frames):
            n = frames.numel()
            y = torch.randint(0, 40, (n,), generator=gen)
            x = torch.randint(0, 40, (n,), generator=gen)
            p = torch.stack([frames.cpu().long() + 1, y, x], 1)
            p[torch.rand(n, generator=gen) < 0.1] = 0  # special tokens at (0, 0, 0)
            return p.int().to(device)

        kw.update(q_pos=positions(q_frame), k_pos=positions(k_frame))
        if sections is not None:
            kw["rope_sections"] = sections
    if gate == "rows":
        kw["head_gate"] = torch.rand(B, Nq, H, generator=gen, dtype=torch.float64).to(dtype=dtype, device=device)
    elif gate == "heads":
        kw["head_gate"] = torch.rand(B, H, generator=gen, dtype=torch.float64).to(dtype=dtype, device=device)
    return q, k, v, kw


def sections_for(D, odd):
    if D == 64:
        return (21, 21, 22) if odd else (20, 22, 22)
    third = D // 3
    return (third + 1, third, D - 2 * third - 1) if odd else (D - 2 * (D // 3 // 2 * 2), D // 3 // 2 * 2, D // 3 // 2 * 2)


@pytest.mark.parametrize("device", DEVICES)
@given(
    q_counts=st.lists(st.integers(0, 90), min_size=1, max_size=6),
    window=st.integers(1, 8), H=st.integers(1, 3), D=st.sampled_from([8, 24, 64]),
    rope=st.booleans(), odd=st.booleans(), gate=st.sampled_from(["rows", "heads", None]),
    seed=st.integers(0, 2**16),
)
def test_flat_layout_matches_reference(device, q_counts, window, H, D, rope, odd, gate, seed):
    require_attention_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    if sum(q_counts) == 0:
        q_counts = q_counts + [1]
    q, k, v, kw = make_case(2, H, D, q_counts, q_counts, dtype=dtype, device=device, seed=seed,
                            rope=rope, sections=sections_for(D, odd) if rope else None, gate=gate)
    poison_cuda_cache(device)
    o = hk.local_attention(q, k, v, window=window, **kw)
    r = reference_local_attention(q.double(), k.double(), v.double(), window=window,
                                  **{n: (x.double() if n == "head_gate" else x) for n, x in kw.items()})
    assert o.shape == q.shape and o.dtype == q.dtype
    assert rel_err(o, r) < tol or float(r.norm()) == 0.0


@pytest.mark.parametrize("device", DEVICES)
@given(F=st.integers(1, 12), P=st.integers(1, 70), window=st.integers(1, 12), seed=st.integers(0, 2**16))
def test_streaming_call_equals_rows_of_flat_call(device, F, P, window, seed):
    """Queries of the newest frame against a cache of the last `window` frames give the
    matching rows of the flat call over all frames."""
    require_attention_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    counts = [P] * F
    q, k, v, kw = make_case(1, 2, 64, counts, counts, dtype=dtype, device=device, seed=seed)
    flat = hk.local_attention(q, k, v, window=window, **kw)
    first_cached = max(0, F - window)
    ks = slice(first_cached * P, F * P)
    qs = slice((F - 1) * P, F * P)
    stream = hk.local_attention(
        q[:, qs], k[:, ks], v[:, ks], q_frame=kw["q_frame"][qs], k_frame=kw["k_frame"][ks],
        window=window, q_pos=kw["q_pos"][qs], k_pos=kw["k_pos"][ks], head_gate=kw["head_gate"][:, qs],
    )
    assert rel_err(stream, flat[:, qs]) < tol


@pytest.mark.parametrize("device", DEVICES)
def test_fully_masked_rows_are_zero(device):
    require_attention_kernel(device)
    dtype, _ = exact_dtype_and_tol(device)
    # queries of frames 5..6 against keys of frames 0..1 with window 2: nothing visible
    q, k, v, kw = make_case(1, 2, 16, [3, 4], [5, 5], dtype=dtype, device=device, seed=1, q_first_frame=5,
                            rope=False)
    o = hk.local_attention(q, k, v, window=2, **kw)
    assert torch.equal(o, torch.zeros_like(o))
    leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    grads = torch.autograd.grad(hk.local_attention(*leaves, window=2, **kw).sum(), leaves)
    assert all(torch.isfinite(g).all() and float(g.abs().sum()) == 0.0 for g in grads)


@pytest.mark.parametrize("device", DEVICES)
@given(counts=st.lists(st.integers(1, 70), min_size=1, max_size=5), window=st.integers(1, 4),
       gate=st.sampled_from(["rows", "heads", None]), rope=st.booleans(), seed=st.integers(0, 2**16))
def test_backward_matches_reference(device, counts, window, gate, rope, seed):
    require_attention_kernel(device)
    dtype, tol = exact_dtype_and_tol(device)
    q, k, v, kw = make_case(2, 2, 24, counts, counts, dtype=dtype, device=device, seed=seed,
                            rope=rope, sections=(8, 7, 9) if rope else None, gate=gate)
    names = ["q", "k", "v"] + (["head_gate"] if gate else [])
    tensors = [q, k, v] + ([kw.pop("head_gate")] if gate else [])
    leaves = [x.clone().requires_grad_() for x in tensors]
    leaves64 = [x.detach().double().requires_grad_() for x in tensors]
    do = torch.randn(q.shape, dtype=torch.float64, device=device)
    outs = []
    for fn, xs in ((hk.local_attention, leaves), (reference_local_attention, leaves64)):
        o = fn(*xs[:3], window=window, head_gate=xs[3] if gate else None, **kw)
        outs.append(torch.autograd.grad((o.double() * do).sum(), xs))
    for name, a, b in zip(names, *outs):
        assert a.dtype == tensors[names.index(name)].dtype
        assert rel_err(a, b) < 10 * tol or float(b.norm()) == 0.0, name


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=str)
def test_low_precision(device, dtype):
    require_attention_kernel(device)
    q, k, v, kw = make_case(2, 4, 64, [50] * 5, [50] * 5, dtype=dtype, device=device, seed=7)
    o = hk.local_attention(q, k, v, window=3, **kw)
    r = reference_local_attention(q.double(), k.double(), v.double(), window=3,
                                  **{n: (x.double() if n == "head_gate" else x) for n, x in kw.items()})
    assert o.dtype == dtype and rel_err(o, r) < (CUDA_TOL if device == "cuda" else TOL)[dtype]


@pytest.mark.parametrize("device", DEVICES)
@given(N=st.integers(1, 50), D=st.sampled_from([6, 64]), seed=st.integers(0, 2**16))
def test_rope3d_matches_reference_and_is_orthogonal(device, N, D, seed):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(2, N, 3, D, generator=gen, dtype=torch.float64).to(device)
    pos = torch.randint(0, 50, (N, 3), generator=gen).int().to(device)
    pos[0] = 0
    sections = (21, 21, 22) if D == 64 else (3, 1, 2)
    y = hk.rope3d(x, pos, sections)
    assert rel_err(y, rope3d_reference(x, pos, sections)) < 1e-12
    assert torch.allclose(y.norm(dim=-1), x.norm(dim=-1))  # a rotation keeps norms
    assert torch.equal(y[:, 0], x[:, 0])  # (0, 0, 0) is left unrotated



def test_rope3d_gradcheck():
    pos = torch.tensor([[0, 0, 0], [3, 1, 4], [2, 7, 1]], dtype=torch.int32)
    x = torch.randn(1, 3, 2, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: hk.rope3d(t, pos, (3, 1, 2)), (x,))


def test_rope3d_rotate_half_rule_by_hand():
    # one section of 4 rotating channels (r = 4): pairs (0, 2), (1, 3); angles p·base^(-2j/4)
    x = torch.arange(1.0, 7.0, dtype=torch.float64).view(1, 1, 1, 6)  # sections (4, 1, 1)
    pos = torch.tensor([[2, 5, 7]], dtype=torch.int32)
    y = hk.rope3d(x, pos, (4, 1, 1), base=100.0)[0, 0, 0]
    a0, a1 = 2.0, 2.0 * 100.0 ** -0.5
    c0, s0, c1, s1 = map(float, (torch.tensor(a0).cos(), torch.tensor(a0).sin(), torch.tensor(a1).cos(), torch.tensor(a1).sin()))
    expected = [1 * c0 - 3 * s0, 2 * c1 - 4 * s1, 3 * c0 + 1 * s0, 4 * c1 + 2 * s1, 5.0, 6.0]
    torch.testing.assert_close(y, torch.tensor(expected, dtype=torch.float64))


def test_mask_rule():
    qf = torch.tensor([0, 1, 1, 4], dtype=torch.int32)
    kf = torch.tensor([0, 0, 1, 2, 3, 4], dtype=torch.int32)
    m = local_attention_mask(qf, kf, window=2)
    assert m.tolist() == [
        [True, True, False, False, False, False],
        [True, True, True, False, False, False],
        [True, True, True, False, False, False],
        [False, False, False, False, True, True],
    ]


def test_gradcheck_fp64():
    q, k, v, kw = make_case(1, 2, 8, [3, 5, 4], [3, 5, 4], dtype=torch.float64, device="cpu", seed=3,
                            sections=(3, 3, 2))
    gate = kw.pop("head_gate")
    inputs = [x.clone().requires_grad_() for x in (q, k, v, gate)]
    f = lambda q, k, v, g: hk.local_attention(q, k, v, window=2, head_gate=g, **kw)  # noqa: E731
    assert torch.autograd.gradcheck(f, inputs)


def test_opcheck_and_compile():
    q, k, v, kw = make_case(1, 2, 64, [40, 30, 50], [40, 30, 50], dtype=torch.float32, device="cpu", seed=4)
    op = torch.ops.horizonstream.local_attention_fwd
    args = (q, k, v, kw["q_frame"], kw["k_frame"], 2, kw["q_pos"], kw["k_pos"], [21, 21, 22], 100.0,
            kw["head_gate"], 0.125)
    torch.library.opcheck(op, args)
    grad_args = tuple(x.clone().requires_grad_() if i in (0, 1, 2, 10) else x for i, x in enumerate(args))
    torch.library.opcheck(op, grad_args)
    torch.library.opcheck(op, (q, k, v, kw["q_frame"], kw["k_frame"], 1, None, None, [21, 21, 22], 100.0, None, 0.125))
    o, lse = op(*args)
    torch.library.opcheck(torch.ops.horizonstream.local_attention_bwd,
                          (torch.randn_like(o), q, k, v, o, lse) + args[3:])
    torch.library.opcheck(torch.ops.horizonstream.rope3d, (q, kw["q_pos"], [21, 21, 22], 100.0, False))

    f = torch.compile(lambda q, k, v, g: hk.local_attention(q, k, v, window=2, head_gate=g,
                                                           **{n: x for n, x in kw.items() if n != "head_gate"}),
                      fullgraph=True, backend="aot_eager")
    leaves = [x.clone().requires_grad_() for x in (q, k, v, kw["head_gate"])]
    out = f(*leaves)
    torch.testing.assert_close(out, hk.local_attention(q, k, v, window=2, **kw))
    out.sum().backward()
    assert all(x.grad is not None for x in leaves)


def test_bad_inputs():
    q, k, v, kw = make_case(1, 2, 64, [4, 4], [4, 4], dtype=torch.float32, device="cpu", seed=0)
    la = hk.local_attention
    with pytest.raises(ValueError, match=r"'q_frame' must have shape \[Nq\] = \[8\], got \[7\]"):
        la(q, k, v, window=1, **{**kw, "q_frame": kw["q_frame"][:7]})
    with pytest.raises(TypeError, match=r"'k_frame' must be an integer tensor"):
        la(q, k, v, window=1, **{**kw, "k_frame": kw["k_frame"].float()})
    with pytest.raises(ValueError, match=r"'window' must be >= 1, got 0"):
        la(q, k, v, window=0, **kw)
    with pytest.raises(TypeError, match=r"'window' must be an int"):
        la(q, k, v, window=2.0, **kw)
    with pytest.raises(ValueError, match=r"'q_pos' must have shape \[Nq, 3\] = \[8, 3\], got \[8, 2\]"):
        la(q, k, v, window=1, **{**kw, "q_pos": kw["q_pos"][:, :2]})
    with pytest.raises(TypeError, match=r"'k_pos' must be an integer tensor"):
        la(q, k, v, window=1, **{**kw, "k_pos": kw["k_pos"].float()})
    with pytest.raises(ValueError, match=r"both q_pos and k_pos"):
        la(q, k, v, window=1, **{**kw, "k_pos": None})
    with pytest.raises(ValueError, match=r"'rope_sections' must sum to the head dimension D = 64"):
        la(q, k, v, window=1, rope_sections=(20, 20, 20), **kw)
    with pytest.raises(ValueError, match=r"'head_gate' must have shape \[B, H\] = \[1, 2\]"):
        la(q, k, v, window=1, **{**kw, "head_gate": torch.rand(1, 3)})
    with pytest.raises(ValueError, match=r"'k_frame' must be non-decreasing"):
        la(q, k, v, window=1, **{**kw, "k_frame": kw["k_frame"].flip(0)})
    with pytest.raises(ValueError, match=r"'v' must have shape"):
        la(q, k, v[:, :5], window=1, **kw)
    with pytest.raises(TypeError, match=r"'k' must have the dtype of q"):
        la(q, k.double(), v, window=1, **kw)
    with pytest.raises(ValueError, match=r"'pos' must have shape \[N, 3\]"):
        hk.rope3d(q, kw["q_pos"][:3])


@pytest.mark.parametrize("device", DEVICES)
def test_frame_order_check_is_remembered_until_the_vector_changes(device):
    """A frame vector found sorted is not checked again (no host sync per call on CUDA) until
    it is modified in place; views share the version counter; inference tensors (no
    version counter) are checked at every call."""
    import importlib
    la_mod = importlib.import_module("horizonstream_kernels.local_attention")  # the module, not the op
    if device == "cuda":
        require_kernel(device)
    gen = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(1, 6, 2, 8, generator=gen).to(device) for _ in range(3))
    frames = torch.tensor([0, 0, 1, 1, 2, 2], device=device)
    hk.local_attention(q, k, v, q_frame=frames, k_frame=frames, window=2)
    assert la_mod._known_sorted(frames)
    frames[0] = 5  # in place: the next call must see it
    assert not la_mod._known_sorted(frames)
    with pytest.raises(ValueError, match=r"'q_frame' must be non-decreasing"):
        hk.local_attention(q, k, v, q_frame=frames, k_frame=frames, window=2)
    base = torch.tensor([0, 0, 1, 1, 2, 2, 3], device=device)
    view = base[:6]
    hk.local_attention(q, k, v, q_frame=view, k_frame=view, window=2)
    base[1] = 9  # through the base: the view's version moves too
    with pytest.raises(ValueError, match=r"'q_frame' must be non-decreasing"):
        hk.local_attention(q, k, v, q_frame=view, k_frame=view, window=2)
    with torch.inference_mode():
        good = torch.tensor([0, 0, 1, 1, 2, 2], device=device)
        bad = torch.tensor([0, 1, 0, 1, 2, 2], device=device)
        hk.local_attention(q, k, v, q_frame=good, k_frame=good, window=2)
        assert not la_mod._known_sorted(good)
        with pytest.raises(ValueError, match=r"'k_frame' must be non-decreasing"):
            hk.local_attention(q, k, v, q_frame=good, k_frame=bad, window=2)


def test_windows_longer_than_one_key_block_use_online_softmax():
    # 3 frames × 1000 tokens, window 3: the last frame's queries see 3000 keys, more than one
    # 2048-key block, so the running max / sum rescaling between blocks is exercised.
    q, k, v, kw = make_case(1, 1, 8, [1000] * 3, [1000] * 3, dtype=torch.float64, device="cpu",
                            seed=9, sections=(3, 3, 2))
    leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    o = hk.local_attention(*leaves, window=3, **kw)
    r = reference_local_attention(q, k, v, window=3, **kw)
    assert rel_err(o, r) < 1e-10
    do = torch.randn_like(o)
    got = torch.autograd.grad((o * do).sum(), leaves)
    ref_leaves = [x.clone().requires_grad_() for x in (q, k, v)]
    want = torch.autograd.grad((reference_local_attention(*ref_leaves, window=3, **kw) * do).sum(), ref_leaves)
    for a, b in zip(got, want):
        assert rel_err(a, b) < 1e-10
