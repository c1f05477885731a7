"""gradcheck, opcheck and torch.compile for the GLA custom ops (kernels.md §6)."""
import pytest
import torch

import horizonstream_kernels as hk

from .conftest import DEVICES, require_kernel
from .gla_inputs import make_inputs


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("op", [hk.chunk_gla, hk.fused_recurrent_gla], ids=["chunk", "recurrent"])
@pytest.mark.parametrize("T,strength", [(5, 0.5), (70, 0.2), (20, 90.0)])
def test_gradcheck_fp64(device, op, T, strength):
    require_kernel(device)
    if device == "cuda":
        pytest.skip("the CUDA kernels take fp32/bf16/fp16: their gradients are checked against "
                    "autograd of the fp64 recurrence in test_gla.py and test_gla_cuda.py")
    q, k, v, g, h0 = make_inputs(1, T, 2, 3, 4, strength=strength, device=device, with_state=True)
    inputs = [x.requires_grad_() for x in (q, k, v, g, h0)]

    def fn(q, k, v, g, h0):
        o, ht = op(q, k, v, g, scale=0.7, initial_state=h0, output_final_state=True)
        return o, ht

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_gradcheck_varlen(device):
    require_kernel(device)
    if device == "cuda":
        pytest.skip("fp64 gradcheck runs on the CPU kernels; CUDA varlen gradients are checked in test_gla.py")
    q, k, v, g, h0 = make_inputs(1, 23, 1, 3, 2, strength=0.5, device=device, with_state=True, n_states=3)
    cu = torch.tensor([0, 7, 7, 23], device=device)
    inputs = [x.requires_grad_() for x in (q, k, v, g, h0)]
    fn = lambda *a: hk.chunk_gla(*a[:4], initial_state=a[4], output_final_state=True, cu_seqlens=cu)  # noqa: E731
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def _opcheck_cases(device):
    q, k, v, g, h0 = make_inputs(2, 70, 2, 8, 6, strength=0.5, dtype=torch.float32, device=device,
                                 with_state=True)
    q1, k1, v1, g1, h1 = make_inputs(1, 50, 2, 8, 6, dtype=torch.float32, device=device,
                                     with_state=True, n_states=2)
    cu = torch.tensor([0, 20, 50], device=device)
    grad = lambda *xs: [x.clone().requires_grad_() for x in xs]  # noqa: E731
    return [
        (q, k, v, g, 0.3, h0, None),
        (q, k, v, g, 0.3, None, None),
        (*grad(q, k, v, g), 0.3, *grad(h0), None),
        (*grad(q1, k1, v1, g1), 0.3, *grad(h1), cu),
    ]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["chunk_gla_fwd", "fused_recurrent_gla_fwd"])
def test_opcheck_forward(device, name):
    require_kernel(device)
    op = getattr(torch.ops.horizonstream, name)
    for args in _opcheck_cases(device):
        torch.library.opcheck(op, args)


@pytest.mark.parametrize("device", DEVICES)
def test_opcheck_backward_and_step(device):
    require_kernel(device)
    q, k, v, g, h0 = make_inputs(2, 70, 2, 8, 6, strength=0.5, dtype=torch.float32, device=device,
                                 with_state=True)
    do = torch.randn_like(v)
    torch.library.opcheck(torch.ops.horizonstream.chunk_gla_bwd, (q, k, v, g, do, h0.clone(), 0.3, h0, None))
    torch.library.opcheck(torch.ops.horizonstream.chunk_gla_bwd, (q, k, v, g, do, None, 0.3, None, None))
    # strided inputs: the fake kernel must report the contiguous outputs the kernel returns
    qt = q.transpose(1, 2).contiguous().transpose(1, 2)
    torch.library.opcheck(torch.ops.horizonstream.chunk_gla_bwd, (qt, k, v, g, do, None, 0.3, None, None))
    q, k, v, g, h0 = make_inputs(2, 3, 2, 8, 6, dtype=torch.float32, device=device, with_state=True)
    torch.library.opcheck(torch.ops.horizonstream.gla_step_, (q, k, v, g, h0, 0.3))


@pytest.mark.parametrize("device", DEVICES)
def test_torch_compile_fullgraph(device):
    require_kernel(device)
    q, k, v, g, h0 = make_inputs(2, 70, 2, 8, 6, strength=0.5, dtype=torch.float32, device=device,
                                 with_state=True)

    def layer(q, k, v, g, h0):
        o, ht = hk.chunk_gla(q, k, v, g, initial_state=h0, output_final_state=True)
        o2, _ = hk.fused_recurrent_gla(q, k, v, g, initial_state=ht)
        return (o + o2).sum()

    compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
    eager_leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
    out = compiled(*leaves)
    ref = layer(*eager_leaves)
    torch.testing.assert_close(out, ref)
    out.backward()
    ref.backward()
    for a, b in zip(leaves, eager_leaves):
        torch.testing.assert_close(a.grad, b.grad)


def test_torch_compile_varlen_and_step():
    q, k, v, g, h0 = make_inputs(1, 50, 2, 8, 6, dtype=torch.float32, with_state=True, n_states=2)
    cu = torch.tensor([0, 20, 50])
    f = torch.compile(lambda *a: hk.chunk_gla(*a, cu_seqlens=cu, output_final_state=True), fullgraph=True,
                      backend="aot_eager")
    o, ht = f(q, k, v, g, 0.5, h0)
    ro, rh = hk.chunk_gla(q, k, v, g, 0.5, h0, True, cu)
    torch.testing.assert_close(o, ro)
    torch.testing.assert_close(ht, rh)

    state, ref_state = h0[:1].clone(), h0[:1].clone()
    step = torch.compile(lambda *a: hk.gla_step(*a), fullgraph=True, backend="aot_eager")
    xs = [x[:, :4] for x in (q, k, v, g)]
    torch.testing.assert_close(step(*xs, state), hk.gla_step(*xs, ref_state))
    torch.testing.assert_close(state, ref_state)


def test_torch_compile_inductor_fullgraph():
    """The default backend (Inductor) compiles a graph around the custom ops."""
    q, k, v, g, h0 = make_inputs(1, 70, 2, 8, 6, strength=0.5, dtype=torch.float32, with_state=True)

    def layer(q, k, v, g, h0):
        o, ht = hk.chunk_gla(q * 2.0, k, v, g, initial_state=h0, output_final_state=True)
        return o.relu().sum() + ht.sum()

    compiled = torch.compile(layer, fullgraph=True)
    torch.testing.assert_close(compiled(q, k, v, g, h0), layer(q, k, v, g, h0))
