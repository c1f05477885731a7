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
    for name, a, b in zip("q k v g h0".split(), got, want):
        if name == "g":
            # dg is a reverse cumulative sum of q⊙dq − k⊙dk: measure against those terms
            scale = (leaves64[0] * want[0]).norm() + (leaves64[1] * want[1]).norm()
            err = float(((a.double() - b).norm() / scale).detach())
        else:
            err = rel_err(a, b)
        assert err < BWD_TOL[dtype], (name, err)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_recurrent_and_step_at_decode_shapes(dtype):
    require_kernel("cuda")
    q, k, v, g, h0 = _inputs(63, 64, "logsigmoid", dtype, seed=5, B=4, H=16)
    o, ht = hk.fused_recurrent_gla(q, k, v, g, initial_state=h0, output_final_state=True)
    ro, rh = chunk_gla_reference(*(x.double() for x in (q, k, v, g)), initial_state=h0.double(),
                                 output_final_state=True)
    assert rel_err(o, ro) < FWD_TOL[dtype] and rel_err(ht, rh) < FWD_TOL[dtype]
    state = h0.clone()
    outs = [hk.gla_step(*(x[:, t : t + 1] for x in (q, k, v, g)), state) for t in range(63)]
    assert rel_err(torch.cat(outs, 1), ro) < FWD_TOL[dtype] and rel_err(state, rh) < FWD_TOL[dtype]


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
