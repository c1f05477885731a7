"""How operand rounding in chunk_gla's backward moves the errors the CUDA tests measure.

Emulates the chunked backward of csrc/cuda/gla.cu (64-token chunks, factorised decays, the
states entering and the state gradients leaving each chunk) in fp64, rounding chosen
operands to TF32 (10-bit mantissa) or bf16 (8-bit) before each product, and compares dq and
dg with autograd of the fp64 reference, using the metrics of tests/test_gla_cuda.py (dg
against ‖q⊙dq‖ + ‖k⊙dk‖). Inputs as in test_forward_and_backward_at_fla_shapes: bf16 q, k, v,
mild gates, and do in bf16, the dtype in which autograd hands it to the op.

    python benchmarks/emulate_gla_bwd_rounding.py [T]     (T a multiple of 64; default 4096)

Findings (benchmarks/NOTES.md, sixth session) decide which operands a bf16 backward must keep
at split (hi + lo) precision.
"""
import sys

import torch
import torch.nn.functional as F

from horizonstream_kernels.reference import chunk_gla_reference
from operand_rounding import bf16, bf16_hi_lo, exact, tf32


def main(T: int = 4096, B: int = 2, H: int = 3, D: int = 64, C: int = 64) -> None:
    torch.manual_seed(0)
    q, k, v = (torch.randn(B, T, H, D).bfloat16().double() for _ in range(3))
    g = (F.logsigmoid(torch.randn(B, T, H, D)) / 16).double()
    h0 = torch.randn(B, H, D, D).double() * 0.1
    scale = D ** -0.5
    leaves = [x.clone().requires_grad_() for x in (q, k, v, g, h0)]
    o, ht = chunk_gla_reference(*leaves[:4], initial_state=leaves[4], output_final_state=True)
    do = torch.randn_like(o).bfloat16().double()
    dht = torch.randn_like(ht)
    want = torch.autograd.grad((o * do).sum() + (ht * dht).sum(), leaves)
    N = T // C

    def chunks(x):  # [B, T, H, ·] -> [B, H, N, C, ·]
        return x.view(B, N, C, H, -1).permute(0, 3, 1, 2, 4)

    qc, kc, vc, gc, dc = map(chunks, (q, k, v, g, do))
    b = gc.cumsum(3)
    bL = b[:, :, :, -1:, :]
    S, entering = h0.clone(), []
    for n in range(N):
        entering.append(S)
        S = S * bL[:, :, n, 0, :, None].exp() + (kc[:, :, n] * (bL[:, :, n] - b[:, :, n]).exp()).transpose(-1, -2) @ vc[:, :, n]
    final = S
    dH, leaving = dht.clone(), [None] * N
    for n in reversed(range(N)):
        leaving[n] = dH
        dH = dH * bL[:, :, n, 0, :, None].exp() + (scale * qc[:, :, n] * b[:, :, n].exp()).transpose(-1, -2) @ dc[:, :, n]
    S_c, dH_c = torch.stack(entering, 2), torch.stack(leaving, 2)
    mask = torch.tril(torch.ones(C, C, dtype=torch.float64))

    def backward(r_state, r_gated, r_dA):
        qt, kt = r_gated(scale * qc * b.exp()), r_gated(kc * (-b).exp())
        dA = r_dA((dc @ vc.transpose(-1, -2)) * mask)
        dqs = (dc @ r_state(S_c).transpose(-1, -2)) * b.exp() + (dA @ kt) * b.exp()
        dkk = (vc @ r_state(dH_c).transpose(-1, -2)) * (bL - b).exp() + (dA.transpose(-1, -2) @ qt) * (-b).exp()
        unchunk = lambda x: x.permute(0, 2, 3, 1, 4).reshape(B, T, H, -1)  # noqa: E731
        dq, dk = unchunk(scale * dqs), unchunk(dkk)
        dg = (q * dq - k * dk).flip(1).cumsum(1).flip(1) + (dht * final).sum(-1)[:, None]
        return dq, dg

    ref_scale = (q * want[0]).norm() + (k * want[1]).norm()
    print(f"T = {T}: relative error of dq, and of dg against ‖q⊙dq‖ + ‖k⊙dk‖ (the test's bound: 2e-2)")
    for name, rs, rg, ra in [("exact", exact, exact, exact),
                             ("TF32 everywhere (the TF32 kernels)", tf32, tf32, tf32),
                             ("bf16 everywhere", bf16, bf16, bf16),
                             ("bf16; states TF32", tf32, bf16, bf16),
                             ("bf16; gated operands TF32", bf16, tf32, bf16),
                             ("bf16; states + gated operands TF32", tf32, tf32, bf16),
                             ("chunk_grad16: states + gated hi+lo", bf16_hi_lo, bf16_hi_lo, bf16)]:
        dq, dg = backward(rs, rg, ra)
        print(f"  {name:38s} dq {float((dq - want[0]).norm() / want[0].norm()):.2e}"
              f"  dg {float((dg - want[3]).norm() / ref_scale):.2e}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 4096)
