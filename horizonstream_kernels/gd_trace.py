"""Where the time of chunk_gated_delta's forward goes, block by block (a diagnostic).

With ``HORIZONSTREAM_GD_TRACE=<file>`` set, a CUDA forward that runs the bf16 UT transform
(gd_prep16) and the bf16 forward state pass (gd_state16, "the walk"), or for fp32 inputs the
compact transform (K = 64, without the in-op preparation inside it) and the split walk, records,
for every block of both kernels, the SM it ran on and its start and end on the GPU's global nanosecond timer;
the transform's blocks also record the SM cycles of their five phases, the walk's blocks the
cycles spent polling the transform's flags (HORIZONSTREAM_GD_OVERLAP). The op writes them to
<file> after synchronising (csrc/cuda/gated_delta.cu, run_forward_passes). This module reads
such a file and summarises it; run as a script on a GPU, it traces the release forward
(1, 35490, 16, 64, 64, bf16 or with ``--dtype float32`` fp32) with the walk beside the
transform (``on``), after the transform's overlap form (``serial``) and after the plain
transform (``off``)::

    python -m horizonstream_kernels.gd_trace [--T 35490] [--dtype float32] [--json out.json]

What it answers: whether the transform's blocks run slower beside a walk block (the SMs that
hold one) or everywhere (memory), how many of them an SM holds at a time, and in which phase a
block's time goes.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import dataclass

import torch

MAGIC = 0x48534754
PREP_PHASES = ("loads + scan", "pair products", "solve", "W and U", "flag")


@dataclass
class Trace:
    """One traced forward. prep: [C·H, 8] int64 per transform block (SM, start ns, end ns, the
    cycles of PREP_PHASES; the file has the SM's cycle counter at the phases' bounds);
    prep_tiled: [C·H] bool, whether the block solved by register tiles (HORIZONSTREAM_GD_SOLVE);
    walk: [blocks, 4] int64 per walk block (SM, start ns, end ns, cycles polling flags);
    overlapped: whether the walk ran beside the transform; clock_khz: the SM clock the device
    reports, its maximum (cycles → time at that clock: a lower bound of the real time when
    the SMs ran slower)."""

    prep: torch.Tensor
    prep_tiled: torch.Tensor
    walk: torch.Tensor
    overlapped: bool
    clock_khz: int


def read_trace(path) -> Trace:
    """The Trace in a file written under HORIZONSTREAM_GD_TRACE."""
    with open(path, "rb") as f:
        raw_bytes = bytearray(f.read())
    if len(raw_bytes) % 8 != 0 or len(raw_bytes) < 40:
        raise ValueError(f"{path}: not a HORIZONSTREAM_GD_TRACE file ({len(raw_bytes)} bytes)")
    data = torch.frombuffer(raw_bytes, dtype=torch.int64)
    if int(data[0]) != MAGIC:
        raise ValueError(f"{path}: not a HORIZONSTREAM_GD_TRACE file")
    n_prep, n_walk, overlapped, khz = (int(x) for x in data[1:5])
    if data.numel() != 5 + 9 * n_prep + 4 * n_walk:
        raise ValueError(f"{path}: {data.numel()} values, the header announces {5 + 9 * n_prep + 4 * n_walk}")
    raw = data[5:5 + 9 * n_prep].view(n_prep, 9)
    sm = raw[:, :1] & 0xFFFFFFFF
    tiled = (raw[:, 0] >> 32) & 1 == 1
    prep = torch.cat([sm, raw[:, 1:3], raw[:, 4:] - raw[:, 3:-1]], dim=1)  # cycle counter → phase cycles
    walk = data[5 + 9 * n_prep:].view(n_walk, 4).clone()
    return Trace(prep, tiled, walk, bool(overlapped), khz)


def summarize(trace: Trace) -> dict:
    """Times in µs. The transform's blocks split into those on SMs that held a walk block and
    the others: per group the SMs, the blocks, a block's mean duration, the mean number resident
    at a time per SM (Σ durations / the transform's span) and the mean µs of each phase (cycles
    at the reported clock); the spans of both kernels and the walk's mean µs polling."""
    if trace.prep.shape[0] == 0:
        raise ValueError("the trace has no transform blocks (a forward over no chunks)")
    prep, walk = trace.prep.double(), trace.walk.double()
    t0 = min(prep[:, 1].min().item(), walk[:, 1].min().item()) if walk.numel() else prep[:, 1].min().item()
    prep_span = (prep[:, 2].max() - prep[:, 1].min()).item() / 1e3
    walk_sms = set(int(s) for s in trace.walk[:, 0].tolist()) if trace.overlapped else set()
    on_walk_sm = torch.tensor([int(s) in walk_sms for s in trace.prep[:, 0].tolist()], dtype=torch.bool)
    cyc_per_us = trace.clock_khz / 1e3
    groups = {}
    for name, mask in (("beside a walk block", on_walk_sm), ("elsewhere", ~on_walk_sm)):
        if not mask.any():
            continue
        rows = prep[mask]
        n_sms = len(set(int(s) for s in trace.prep[mask, 0].tolist()))
        dur = (rows[:, 2] - rows[:, 1]) / 1e3
        groups[name] = {
            "sms": n_sms,
            "blocks": int(mask.sum()),
            "block_us": dur.mean().item(),
            "resident_per_sm": dur.sum().item() / prep_span / n_sms,
            "phases_us": {p: (rows[:, 3 + i].mean() / cyc_per_us).item() for i, p in enumerate(PREP_PHASES)},
        }
    out = {
        "overlapped": trace.overlapped,
        "prep_span_us": prep_span,
        "prep_start_us": (prep[:, 1].min().item() - t0) / 1e3,
        "groups": groups,
    }
    if walk.numel():
        out["walk_span_us"] = (walk[:, 2].max() - walk[:, 1].min()).item() / 1e3
        out["walk_start_us"] = (walk[:, 1].min().item() - t0) / 1e3
        out["walk_end_after_prep_us"] = (walk[:, 2].max() - prep[:, 2].max()).item() / 1e3
        out["walk_poll_us"] = (walk[:, 3].mean() / cyc_per_us).item()
        out["walk_sms"] = len(set(int(s) for s in trace.walk[:, 0].tolist()))
    return out


def _print(mode: str, s: dict) -> None:
    print(f"== HORIZONSTREAM_GD_OVERLAP={mode}: transform span {s['prep_span_us']:.1f} µs"
          + (f", walk span {s['walk_span_us']:.1f} µs on {s['walk_sms']} SMs (starts at "
             f"{s['walk_start_us']:.1f}, ends {s['walk_end_after_prep_us']:.1f} after the transform; "
             f"{s['walk_poll_us']:.1f} µs polling per block)" if "walk_span_us" in s else ""))
    for name, g in s["groups"].items():
        phases = ", ".join(f"{p} {us:.2f}" for p, us in g["phases_us"].items())
        print(f"   transform blocks {name}: {g['sms']} SMs, {g['blocks']} blocks, {g['block_us']:.2f} µs each, "
              f"{g['resident_per_sm']:.2f} resident per SM; phases (µs at the reported maximum clock): {phases}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--T", type=int, default=35490)
    ap.add_argument("--H", type=int, default=16)
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    ap.add_argument("--reps", type=int, default=3, help="traced forwards per mode (the last is kept)")
    ap.add_argument("--json", help="write the summaries here")
    args = ap.parse_args(argv)
    import horizonstream_kernels as hk
    from horizonstream_kernels.bench import _gated_delta_inputs

    if not torch.cuda.is_available():
        raise SystemExit("gd_trace needs a CUDA GPU")
    dtype = getattr(torch, args.dtype)
    q, k, v, g, beta, A_log, dt_bias = _gated_delta_inputs((1, args.T, args.H, 64, 64), dtype, "cuda")
    results = {}
    saved = {var: os.environ.get(var) for var in ("HORIZONSTREAM_GD_OVERLAP", "HORIZONSTREAM_GD_TRACE",
                                                   "HORIZONSTREAM_GD_FUSED_PREPARE32")}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("on", "serial", "off"):
            path = os.path.join(tmp, f"{mode}.bin")
            os.environ["HORIZONSTREAM_GD_OVERLAP"] = mode
            os.environ["HORIZONSTREAM_GD_TRACE"] = path
            # (fp32: the traced transform is the one without the in-op preparation inside it)
            os.environ["HORIZONSTREAM_GD_FUSED_PREPARE32"] = "off"
            try:
                for _ in range(args.reps):
                    with torch.no_grad():
                        hk.chunk_gated_delta(q, k, v, g, beta, A_log=A_log, dt_bias=dt_bias,
                                             use_qk_l2norm_in_kernel=True, use_gate_in_kernel=True)
            finally:
                for var, value in saved.items():  # the caller's values back
                    if value is None:
                        os.environ.pop(var, None)
                    else:
                        os.environ[var] = value
            results[mode] = summarize(read_trace(path))
            _print(mode, results[mode])
    if args.json:
        with open(args.json, "w") as f:
            summary = {"device": torch.cuda.get_device_name(), "dtype": args.dtype, "T": args.T, "H": args.H,
                       "modes": results}
            json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
