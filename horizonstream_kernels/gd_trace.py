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
hold one) or everywhere (memory), how many of them an SM holds at a time, in which phase a
block's time goes, and (from the walk's timer at every 16th step) how far the walk trails the
transform along the sequence and at what pace each goes: whether the walk waits on the
transform or the transform's end waits on the walk.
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
# the transform's forms of the solve, by the value in bits 32–33 of a record's SM word
SOLVE_FORMS = ("rows", "tiled", "mma")
# a walk block's record: 4 values, then the timer at every 16th step (gd16::kWalkTraceSteps)
WALK_STEP_SAMPLES = 60
WALK_STEP_STRIDE = 16


@dataclass
class Trace:
    """One traced forward. prep: [C·H, 8] int64 per transform block (SM, start ns, end ns, the
    cycles of PREP_PHASES; the file has the SM's cycle counter at the phases' bounds);
    prep_tiled: [C·H] bool, whether the block solved by register tiles (HORIZONSTREAM_GD_SOLVE);
    prep_solve: [C·H] int64, the block's form of the solve (SOLVE_FORMS: 0 rows, 1 tiled, 2 mma);
    walk: [blocks, 4] int64 per walk block (SM, start ns, end ns, cycles polling flags);
    walk_steps: [blocks, WALK_STEP_SAMPLES] int64, the global ns timer at the top of the walk's
    steps 0, 16, 32, … (0 where a block has fewer steps; [blocks, 0] in files written before the
    samples existed); overlapped: whether the walk ran beside the transform; clock_khz: the SM clock the device
    reports, its maximum (cycles → time at that clock: a lower bound of the real time when
    the SMs ran slower)."""

    prep: torch.Tensor
    prep_tiled: torch.Tensor
    walk: torch.Tensor
    overlapped: bool
    clock_khz: int
    walk_steps: torch.Tensor = None
    prep_solve: torch.Tensor = None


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
    # (walk records of 4 values, or 4 + the step samples since run 41's session)
    sizes = {5 + 9 * n_prep + width * n_walk: width for width in (4, 4 + WALK_STEP_SAMPLES)}
    if data.numel() not in sizes:
        raise ValueError(f"{path}: {data.numel()} values, the header announces "
                         + " or ".join(str(n) for n in sorted(sizes)))
    width = sizes[data.numel()]
    raw = data[5:5 + 9 * n_prep].view(n_prep, 9)
    sm = raw[:, :1] & 0xFFFFFFFF
    solve = (raw[:, 0] >> 32) & 3  # (gdprep16::kSolve*; the fp32 transforms set bit 32 alone, tiled)
    tiled = solve == 1
    prep = torch.cat([sm, raw[:, 1:3], raw[:, 4:] - raw[:, 3:-1]], dim=1)  # cycle counter → phase cycles
    records = data[5 + 9 * n_prep:].view(n_walk, width)
    return Trace(prep, tiled, records[:, :4].clone(), bool(overlapped), khz, records[:, 4:].clone(), solve.clone())


def summarize(trace: Trace, heads: int | None = None) -> dict:
    """Times in µs. The transform's blocks split into those on SMs that held a walk block and
    the others: per group the SMs, the blocks, a block's mean duration, the mean number resident
    at a time per SM (Σ durations / the transform's span) and the mean µs of each phase (cycles
    at the reported clock); the spans of both kernels and the walk's mean µs polling. With
    `heads` (a trace of one sequence of that many heads, whose walk has step samples): how far
    the walk trails the transform along the sequence, walk_lag_us ({chunk: the mean over walk
    blocks of the time the block reached the chunk's step minus the time the transform finished
    that (chunk, head)}, at the first chunk, a quarter, half, three quarters and the last sample),
    and the pace of each, µs per chunk over the first and the second half of the samples
    (walk_chunk_us: the walk's steps; prep_chunk_us: the transform's completions, by the time the
    last head's block of a chunk ended)."""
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
    if heads and trace.walk_steps is not None and trace.walk_steps.shape[1] > 1 and walk.numel():
        out.update(_walk_lag(trace, heads))
    return out


def _walk_lag(trace: Trace, heads: int) -> dict:
    """summarize's walk_lag_us, walk_chunk_us and prep_chunk_us (see there)."""
    n_prep, n_walk = trace.prep.shape[0], trace.walk.shape[0]
    if n_prep % heads or n_walk % heads:
        raise ValueError(f"{n_prep} transform and {n_walk} walk blocks: not one sequence of {heads} heads")
    chunks = n_prep // heads
    end = trace.prep[:, 2].double().view(chunks, heads)  # [chunk][head]: when its transform block ended
    steps = trace.walk_steps.double()
    n_samples = min(steps.shape[1], (chunks - 1) // WALK_STEP_STRIDE + 1)
    sample_chunks = [WALK_STEP_STRIDE * i for i in range(n_samples)]
    block_heads = torch.arange(n_walk) % heads  # (record b: column slice b // heads, head b % heads)
    lag = torch.stack([(steps[:, i] - end[c, block_heads]) for i, c in enumerate(sample_chunks)], dim=1) / 1e3
    mean_lag = lag.mean(0)
    picks = sorted({0, n_samples // 4, n_samples // 2, 3 * n_samples // 4, n_samples - 1})
    half = n_samples // 2
    out = {"walk_lag_us": {sample_chunks[i]: mean_lag[i].item() for i in picks}}
    if half >= 1:
        walk_t = steps[:, :n_samples].mean(0) / 1e3
        prep_t = end.max(1).values[sample_chunks] / 1e3
        # sample bounds of the halves (only the first where the second would hold no interval)
        bounds = [0, half] + ([n_samples - 1] if n_samples - 1 > half else [])

        def pace(t):
            return [((t[b] - t[a]) / (sample_chunks[b] - sample_chunks[a])).item() for a, b in zip(bounds, bounds[1:])]

        out["walk_chunk_us"] = pace(walk_t)
        out["prep_chunk_us"] = pace(prep_t)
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
    if "walk_lag_us" in s:
        lags = ", ".join(f"chunk {c}: {us:.1f}" for c, us in s["walk_lag_us"].items())
        pace = ""
        if "walk_chunk_us" in s:
            fmt = lambda xs: " / ".join(f"{x:.2f}" for x in xs)  # noqa: E731
            pace = (f"; µs per chunk (first / second half): walk {fmt(s['walk_chunk_us'])}, "
                    f"transform {fmt(s['prep_chunk_us'])}")
        print(f"   the walk reaches a chunk this many µs after its transform block ended: {lags}{pace}")


# the variables gd_trace sets itself for each mode (an --env of one would mislabel the modes)
_OWN_ENV = ("HORIZONSTREAM_GD_OVERLAP", "HORIZONSTREAM_GD_TRACE", "HORIZONSTREAM_GD_FUSED_PREPARE32")


def _env_setting(text: str) -> tuple[str, str]:
    """--env's NAME=VALUE as (NAME, VALUE)."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    if name in _OWN_ENV:
        raise argparse.ArgumentTypeError(f"{name} is set by gd_trace itself, for each mode")
    return name, value


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--T", type=int, default=35490)
    ap.add_argument("--H", type=int, default=16)
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    ap.add_argument("--reps", type=int, default=3, help="traced forwards per mode (the last is kept)")
    ap.add_argument("--json", help="write the summaries here")
    ap.add_argument("--env", type=_env_setting, action="append", default=[], metavar="NAME=VALUE",
                    help="an environment variable for the traced calls only (repeatable), e.g. "
                         "HORIZONSTREAM_GD_WALK_COLUMNS=32")
    args = ap.parse_args(argv)
    import horizonstream_kernels as hk
    from horizonstream_kernels.bench import _gated_delta_inputs

    if not torch.cuda.is_available():
        raise SystemExit("gd_trace needs a CUDA GPU")
    dtype = getattr(torch, args.dtype)
    q, k, v, g, beta, A_log, dt_bias = _gated_delta_inputs((1, args.T, args.H, 64, 64), dtype, "cuda")
    results = {}
    extra = dict(args.env)
    saved = {var: os.environ.get(var) for var in (*_OWN_ENV, *extra)}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("on", "serial", "off"):
            path = os.path.join(tmp, f"{mode}.bin")
            os.environ["HORIZONSTREAM_GD_OVERLAP"] = mode
            os.environ["HORIZONSTREAM_GD_TRACE"] = path
            # (fp32: the traced transform is the one without the in-op preparation inside it)
            os.environ["HORIZONSTREAM_GD_FUSED_PREPARE32"] = "off"
            os.environ.update(extra)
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
            results[mode] = summarize(read_trace(path), heads=args.H)
            _print(mode, results[mode])
    if args.json:
        with open(args.json, "w") as f:
            summary = {"device": torch.cuda.get_device_name(), "dtype": args.dtype, "T": args.T, "H": args.H,
                       "env": extra, "modes": results}
            json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
