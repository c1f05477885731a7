"""Output error of chunk_gated_delta and of fla's chunk_kda against an fp64 recurrence, on the
same inputs, with the release's flags (in-op L2 norm, in-op gate from A_log / dt_bias).

Why: the contract asks fp32 results well under 1e-3 relative error (‖out − ref‖ / ‖ref‖ against
fp64), so our fp32 path runs its products on split operands (each a hi and a lo part: 3×TF32,
or bf16x3 since runs 36–39 for the state pass, W and U and the output), where fla's Triton dots
use one TF32 product. This script puts a number on fla's fp32 error beside ours, on a GPU:

    python benchmarks/gd_accuracy_vs_fla.py [--T 4096] [--H 4] [--json out.json]

The fp64 reference is the token recurrence (horizonstream_kernels.reference), run on the GPU.
"""
import argparse
import json

import torch

import horizonstream_kernels as hk
from horizonstream_kernels.bench import _gated_delta_inputs
from horizonstream_kernels.reference import naive_recurrent_gated_delta


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return ((a - b).norm() / b.norm()).item()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--T", type=int, default=4096)
    p.add_argument("--H", type=int, default=4)
    p.add_argument("--json", default=None)
    p.add_argument("--device", default="cuda", help="cpu: a smoke test of this script (no fla there)")
    a = p.parse_args()
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("gd_accuracy_vs_fla: needs a CUDA device (or --device cpu)")
    try:
        from fla.ops.kda import chunk_kda as fla_chunk_kda
    except ImportError:
        fla_chunk_kda = None
        print("fla is not installed: only our error is reported")
    chunk_kda = fla_chunk_kda if a.device == "cuda" else None
    rows = []
    for dtype in (torch.float32, torch.bfloat16):
        # the benchmark's inputs (A ∈ [1, 16], softplus(dt_bias) ∈ [1e-3, 1e-1], β ∈ (0, 1))
        q, k, v, graw, beta, A_log, dt_bias = _gated_delta_inputs((1, a.T, a.H, 64, 64), dtype,
                                                                  torch.device(a.device), seed=5)
        kw = dict(output_final_state=True, use_qk_l2norm_in_kernel=True, use_gate_in_kernel=True, A_log=A_log,
                  dt_bias=dt_bias)
        with torch.no_grad():
            ro, rh = naive_recurrent_gated_delta(*(x.double() for x in (q, k, v, graw, beta)),
                                                 output_final_state=True, use_qk_l2norm_in_kernel=True,
                                                 A_log=A_log.double(), dt_bias=dt_bias.double())
            o, h = hk.chunk_gated_delta(q=q, k=k, v=v, g=graw, beta=beta, **kw)
            row = {"dtype": str(dtype).replace("torch.", ""), "T": a.T, "H": a.H,
                   "ours_out": rel_err(o, ro), "ours_state": rel_err(h, rh)}
            if chunk_kda is not None:
                fo, fh = chunk_kda(q=q, k=k, v=v, g=graw, beta=beta, **kw)
                row.update(fla_out=rel_err(fo, ro), fla_state=rel_err(fh, rh))
        rows.append(row)
        print(" ".join(f"{key}={val:.3e}" if isinstance(val, float) else f"{key}={val}" for key, val in row.items()))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
