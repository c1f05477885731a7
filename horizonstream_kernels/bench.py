"""State-update microbenchmark: `python -m horizonstream_kernels.bench` / `horizonstream-bench`.

Times chunk_gla (forward, forward+backward), fused_recurrent_gla and gla_step on one device
(suite gla; suite local_attention and suite gated_delta — chunk_gated_delta against fla's
chunk_kda — likewise),
beside the naive recurrence and the plain-PyTorch chunked form (and, on a GPU where it is
importable, flash-linear-attention's chunk_gla / fused_recurrent_gla), all in one process.
Every row reports the median time, tokens/s, the bytes the op must move at least (its
inputs read and outputs written once) per second, and the fraction of the memory floor
reached: floor = those bytes / the copy bandwidth measured in the same run.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import re
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional

import torch
import torch.nn.functional as F

from . import _extension
from .bench_local_attention import _with_env
from .gla import chunk_gla, fused_recurrent_gla, gla_step
from .reference.gla import chunk_gla_reference, naive_recurrent_gla

# (B, T, H, K, V). The first CPU shape is the one of the package's CPU performance bar.
CPU_SHAPES = [(1, 2048, 4, 64, 64), (4, 512, 4, 64, 64)]
CPU_FULL_SHAPES = CPU_SHAPES + [(2, 4096, 8, 64, 64), (1, 8192, 4, 128, 128)]
GPU_SHAPES = [(8, 2048, 16, 64, 64), (4, 4096, 16, 128, 128), (1, 28854, 16, 64, 64), (1, 16384, 8, 128, 128)]
# B = 1 sweep over T: where a sequential state pass leaves the GPU idle
GPU_SWEEP = [(1, T, 16, 64, 64) for T in (1024, 2048, 4096, 8192, 16384, 32768, 65536)]
# gla_step: (B, T, H, K, V) of one streaming step
CPU_STEP_SHAPES = [(16, 1, 4, 64, 64), (4, 16, 4, 64, 64)]
GPU_STEP_SHAPES = [(64, 1, 16, 64, 64), (8, 21, 16, 64, 64)]
# The naive recurrence is a Python loop over tokens: only timed up to this many tokens.
NAIVE_MAX_TOKENS = 4096
CHUNK = 64


@dataclass
class Row:
    op: str
    impl: str
    pass_: str
    shape: tuple
    dtype: str
    ms: float
    tflops: float
    tokens_per_s: float
    gbytes_per_s: float
    floor_fraction: float
    note: str = ""


@dataclass
class Report:
    device: str
    device_name: str
    dtype: str
    threads: int
    torch_version: str
    date: str
    copy_bandwidth_gbs: float
    rows: list = field(default_factory=list)
    speedups: dict = field(default_factory=dict)


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{name} ({torch.get_num_threads()} threads)"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[], object], device: torch.device, budget_s: float = 0.4,
            min_reps: int = 3, max_reps: int = 100) -> float:
    """Median wall time of fn in ms after one warm-up call (CUDA: do_bench when available)."""
    if device.type == "cuda":
        try:
            from triton.testing import do_bench

            return float(do_bench(fn, warmup=25, rep=100, return_mode="median"))
        except ImportError:
            pass
    fn()
    _sync(device)
    times = []
    start = time.perf_counter()
    while len(times) < max_reps and (len(times) < min_reps or time.perf_counter() - start < budget_s):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def time_ms_graph(fn: Callable[[], object], device: torch.device) -> Optional[float]:
    """Median time in ms of fn replayed from a CUDA graph (kernel time without the Python and
    launch overhead of an eager call), or None when fn cannot be captured. Used for the
    decode-sized step cases, whose kernels run for microseconds: eager timing there measures
    the host, not the kernel. Both ours and the baselines are timed this way."""
    graph = _capture(fn, device, warmups=3)
    return None if graph is None else time_ms(graph.replay, device)


def _capture(body: Callable[[], object], device: torch.device, warmups: int):
    """A CUDA graph of body() after `warmups` eager runs on a side stream (allocations and
    lazy initialisation out of the capture), or None off CUDA or when body cannot be captured."""
    if device.type != "cuda":
        return None
    try:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(warmups):
                body()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            body()
    except Exception:  # noqa: BLE001 - a baseline that cannot be captured is reported as such
        return None
    return graph


def time_ms_stream(fns, device: torch.device, reps: int = 20, repeats: int = 5) -> Optional[float]:
    """Median time in ms per call of a stream of calls, each on its own state: one CUDA graph
    runs every fn of `fns` once, and is replayed back to back with no cache flush between
    replays. The states together should exceed the L2 cache several times (see
    _stream_states), so that each call reads its state from DRAM and its writes reach DRAM
    during the calls that follow: the steady state of a decode loop, and the same regime as
    copy_bandwidth_gbs's 256 MB copy. Why beside time_ms: triton's do_bench flushes the L2
    cache by writing 256 MB before each call, which leaves the cache full of dirty lines; a
    call that moves tens of MB then also pays their write-back (up to the L2's 50 MB on an
    H100), which is not its own traffic. None when a fn cannot be captured."""

    def every_call():
        for fn in fns:
            fn()

    graph = _capture(every_call, device, warmups=2)
    if graph is None:
        return None
    for _ in range(3):
        graph.replay()
    torch.cuda.synchronize(device)
    times = []
    for _ in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(reps):
            graph.replay()
        end.record()
        torch.cuda.synchronize(device)
        times.append(start.elapsed_time(end) / (reps * len(fns)))
    return statistics.median(times)


def _stream_states(shape, device: torch.device) -> int:
    """How many separate states the "step stream" rows cycle through: together at least 3×
    the L2 cache (and at least 3)."""
    B, T, H, K, V = shape
    state_bytes = B * H * K * V * 4
    l2 = getattr(torch.cuda.get_device_properties(device), "L2_cache_size", 50 * 2**20)
    return max(3, -(-3 * l2 // state_bytes))


def copy_bandwidth_gbs(device: torch.device) -> float:
    """Bytes read + written per second by a large tensor copy on this device. On a GPU the
    faster of the two timings (do_bench's, after its L2 flush, and back-to-back replays with
    no flush, as the "step stream" rows are timed): the reference of the floor column is then
    the demanding one for rows of either kind."""
    n = (256 if device.type == "cuda" else 64) * 2**20 // 4
    src = torch.randn(n, device=device)
    dst = torch.empty_like(src)
    ms = time_ms(lambda: dst.copy_(src), device, budget_s=0.3)
    if device.type == "cuda":
        stream_ms = time_ms_stream([lambda: dst.copy_(src)], device, reps=10)
        if stream_ms is not None:
            ms = min(ms, stream_ms)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


def _gla_inputs(shape, dtype, device, requires_grad=False, seed=0):
    B, T, H, K, V = shape
    gen = torch.Generator(device=device).manual_seed(seed)
    q = torch.randn(B, T, H, K, device=device, generator=gen).to(dtype)
    k = torch.randn(B, T, H, K, device=device, generator=gen).to(dtype)
    v = torch.randn(B, T, H, V, device=device, generator=gen).to(dtype)
    # fla's benchmark gates: logsigmoid(x) / 16, a mild decay
    g = (F.logsigmoid(torch.randn(B, T, H, K, device=device, generator=gen)) / 16).to(dtype)
    xs = [q, k, v, g]
    if requires_grad:
        xs = [x.requires_grad_() for x in xs]
    return xs


def _fwd_bytes(shape, itemsize):
    B, T, H, K, V = shape
    return B * T * H * (3 * K + 2 * V) * itemsize  # q, k, g, v read; o written


def _bwd_bytes(shape, itemsize):
    B, T, H, K, V = shape
    # forward bytes, then q, k, g, v, do read and dq, dk, dg, dv written
    return _fwd_bytes(shape, itemsize) + B * T * H * (6 * K + 4 * V) * itemsize


def _flops(op: str, pass_: str, shape) -> float:
    """Useful FLOPs of the chunked form (C = 64): per token and head 4·K·V for reading and
    writing the state plus 2·C·(K + V) inside the chunk; the backward counts twice the
    forward. The recurrent forms count 4·K·V per token and head."""
    B, T, H, K, V = shape
    if op == "chunk_gla":
        fwd = B * T * H * (4 * K * V + 2 * CHUNK * (K + V))
    else:
        fwd = B * T * H * 4 * K * V
    return fwd * (3 if pass_ == "fwd+bwd" else 1)


def _load_fla(device: torch.device):
    if device.type != "cuda":
        return None
    try:
        from fla.ops.gla import chunk_gla as fla_chunk_gla
        from fla.ops.gla import fused_recurrent_gla as fla_fused_recurrent_gla
    except Exception:  # fla absent or broken: the baseline is simply not shown
        return None
    return fla_chunk_gla, fla_fused_recurrent_gla


def run(device: torch.device, dtype: torch.dtype, full: bool, progress=print,
        suites=("gla", "local_attention"), checkpoint: Optional[Callable[[Report], None]] = None,
        sweep: bool = True, la_shapes: Optional[list] = None, skip: Optional[str] = None) -> Report:
    """Times every case of `suites`; `checkpoint(report)` is called after each row, so a run
    cut short (a time limit on a GPU machine) still leaves the rows it finished.
    la_shapes: the local_attention (F, P, W, H, D) shapes to time (default: all of them).
    skip: a regular expression; rows whose "op pass implementation" it matches (re.search,
    case-sensitive: 'tf32' leaves out the gla TF32-kernel rows, not the "TF32 state pass" ones) are not timed (e.g. the A/B variant rows, or whole ops, when device time is short)."""
    skip_re = re.compile(skip) if skip else None
    keep = lambda op, pass_, impl: skip_re is None or not skip_re.search(f"{op} {pass_} {impl}")  # noqa: E731
    on_gpu = device.type == "cuda"
    ours = _extension.kernel_for("horizonstream::chunk_gla_fwd", device)
    shapes = GPU_SHAPES + (GPU_SWEEP if sweep else []) if on_gpu else (CPU_FULL_SHAPES if full else CPU_SHAPES)
    step_shapes = GPU_STEP_SHAPES if on_gpu else CPU_STEP_SHAPES
    fla = _load_fla(device)
    bw = copy_bandwidth_gbs(device)
    report = Report(str(device), _device_name(device), str(dtype).replace("torch.", ""),
                    torch.get_num_threads(), torch.__version__,
                    _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), bw)
    itemsize = torch.empty((), dtype=dtype).element_size()

    cases = []
    for shape in (shapes if "gla" in suites else []):
        fb, bb = _fwd_bytes(shape, itemsize), _bwd_bytes(shape, itemsize)
        fwd = lambda f: (lambda xs: (lambda: f(*xs)))  # noqa: E731
        if ours:
            cases.append(("chunk_gla", "horizonstream", "fwd", shape, fb, fwd(lambda *x: chunk_gla(*x))))
            cases.append(("chunk_gla", "horizonstream", "fwd+bwd", shape, bb, _fwd_bwd(chunk_gla)))
            if on_gpu and dtype == torch.bfloat16:
                # the TF32 kernels beside the default bf16 tensor-core ones, for A/B in one process
                cases.append(("chunk_gla", "horizonstream (tf32 kernels)", "fwd", shape, fb,
                              lambda xs: _with_env("HORIZONSTREAM_GLA_BF16", "tf32", lambda: chunk_gla(*xs))))
                cases.append(("chunk_gla", "horizonstream (tf32 kernels)", "fwd+bwd", shape, bb,
                              lambda xs: _with_env("HORIZONSTREAM_GLA_BF16", "tf32",
                                                   _with_env("HORIZONSTREAM_GLA_BWD16", "tf32",
                                                             _fwd_bwd(chunk_gla)(xs)))))
                # the bf16 forward's state pass as one walking kernel (HORIZONSTREAM_GLA_WALK)
                # (the default, auto, takes it for many (sequence, head, state tile) triples)
                for walk in ("fused", "scan"):
                    cases.append(("chunk_gla", f"horizonstream ({walk} walk)", "fwd", shape, fb,
                                  lambda xs, w=walk: _with_env("HORIZONSTREAM_GLA_WALK", w, lambda: chunk_gla(*xs))))
                # the scan's chunk increments in fp32 beside the default bf16 ones
                # (HORIZONSTREAM_GLA_FWD_DELTAS), with the scan forced (auto takes the fused walk
                # for many triples, which writes none)
                for deltas in ("bf16", "fp32"):
                    cases.append(("chunk_gla", f"horizonstream ({deltas} state deltas, scan)", "fwd", shape, fb,
                                  lambda xs, d=deltas: _with_env("HORIZONSTREAM_GLA_FWD_DELTAS", d,
                                                                 _with_env("HORIZONSTREAM_GLA_WALK", "scan",
                                                                           lambda: chunk_gla(*xs)))))
                for ahead in ("16", "32"):
                    # the state walks' lookahead (HORIZONSTREAM_GLA_SCAN; default 8) for A/B
                    impl = f"horizonstream (scan lookahead {ahead})"
                    cases.append(("chunk_gla", impl, "fwd", shape, fb,
                                  lambda xs, a=ahead: _with_env("HORIZONSTREAM_GLA_SCAN", a, lambda: chunk_gla(*xs))))
                    cases.append(("chunk_gla", impl, "fwd+bwd", shape, bb,
                                  lambda xs, a=ahead: _with_env("HORIZONSTREAM_GLA_SCAN", a,
                                                                _fwd_bwd(chunk_gla)(xs))))
                # the backward's state passes on the bf16 hi + lo split kernel (HORIZONSTREAM_GLA_BWD_STATES)
                # (walk16: each walk fused with its split products)
                for states in ("split16", "walk16"):
                    cases.append(("chunk_gla", f"horizonstream (bwd: {states} state passes)", "fwd+bwd", shape, bb,
                                  lambda xs, st=states: _with_env("HORIZONSTREAM_GLA_BWD_STATES", st,
                                                                  _fwd_bwd(chunk_gla)(xs))))
                if shape[3] > 64 or shape[4] > 64:
                    # the backward as the K = V = 64 problems of its state blocks (HORIZONSTREAM_GLA_BWD128),
                    # alone and with the split state passes
                    cases.append(("chunk_gla", "horizonstream (bwd: 64-wide blocks)", "fwd+bwd", shape, bb,
                                  lambda xs: _with_env("HORIZONSTREAM_GLA_BWD128", "blocks",
                                                       _fwd_bwd(chunk_gla)(xs))))
                    # the same block problems stacked over the batch, q, k, g read in place (auto's choice)
                    cases.append(("chunk_gla", "horizonstream (bwd: blocks over the batch)", "fwd+bwd", shape, bb,
                                  lambda xs: _with_env("HORIZONSTREAM_GLA_BWD128", "batch",
                                                       _fwd_bwd(chunk_gla)(xs))))
                    for states in ("split16", "walk16"):
                        cases.append(("chunk_gla", f"horizonstream (bwd: 64-wide blocks, {states} states)", "fwd+bwd",
                                      shape, bb,
                                      lambda xs, st=states: _with_env("HORIZONSTREAM_GLA_BWD128", "blocks",
                                                                      _with_env("HORIZONSTREAM_GLA_BWD_STATES", st,
                                                                                _fwd_bwd(chunk_gla)(xs)))))
                if shape[3] <= 64 and shape[4] <= 64:
                    # the TF32 chunk gradient kernel beside the default bf16 one (K, V <= 64)
                    cases.append(("chunk_gla", "horizonstream (bwd: TF32 gradient kernel)", "fwd+bwd", shape, bb,
                                  lambda xs: _with_env("HORIZONSTREAM_GLA_BWD16", "tf32",
                                                       _fwd_bwd(chunk_gla)(xs))))
                    # the 4-warp bf16 gradient kernel beside the default 8-warp one
                    cases.append(("chunk_gla", "horizonstream (bwd: 4-warp gradient kernel)", "fwd+bwd", shape, bb,
                                  lambda xs: _with_env("HORIZONSTREAM_GLA_BWD16", "mma16",
                                                       _fwd_bwd(chunk_gla)(xs))))
            if not on_gpu or shape in GPU_SHAPES:
                cases.append(("fused_recurrent_gla", "horizonstream", "fwd", shape, fb,
                              fwd(lambda *x: fused_recurrent_gla(*x))))
        # the plain-PyTorch chunked form is the CPU baseline of the issue; on a GPU it only
        # costs minutes of autograd at these sizes
        if not on_gpu:
            cases.append(("chunk_gla", "torch chunked (reference)", "fwd", shape, fb,
                          fwd(lambda *x: chunk_gla_reference(*x))))
            cases.append(("chunk_gla", "torch chunked (reference)", "fwd+bwd", shape, bb,
                          _fwd_bwd(chunk_gla_reference)))
        if not on_gpu and shape[0] * shape[1] <= NAIVE_MAX_TOKENS:
            cases.append(("chunk_gla", "naive recurrence", "fwd", shape, fb,
                          fwd(lambda *x: naive_recurrent_gla(*x))))
        if fla is not None:
            cases.append(("chunk_gla", "fla", "fwd", shape, fb, fwd(lambda *x: fla[0](*x))))
            cases.append(("chunk_gla", "fla", "fwd+bwd", shape, bb, _fwd_bwd(fla[0])))
            if not on_gpu or shape in GPU_SHAPES:
                cases.append(("fused_recurrent_gla", "fla", "fwd", shape, fb, fwd(lambda *x: fla[1](*x))))
    for shape in (step_shapes if "gla" in suites else []):
        B, T, H, K, V = shape
        step_bytes = _fwd_bytes(shape, itemsize) + 2 * B * H * K * V * 4  # + state read and written
        # step: one call after do_bench's L2 flush; step graph: the same replayed from a CUDA
        # graph; step stream: consecutive calls on states that exceed the L2 (time_ms_stream)
        for pass_ in (("step", "step graph", "step stream") if on_gpu else ("step",)):
            if ours:
                cases.append(("gla_step", "horizonstream", pass_, shape, step_bytes, _step(gla_step)))
                if on_gpu:  # the scalar recurrence (8 and 4 key groups) beside the default vec4, for A/B
                    scalar = lambda f: _with_env("HORIZONSTREAM_GLA_REC", "scalar", f)  # noqa: E731
                    cases.append(("gla_step", "horizonstream (recurrence: scalar)", pass_, shape, step_bytes,
                                  _step(lambda *a: scalar(lambda: gla_step(*a))())))
                    if K <= 64:
                        cases.append(("gla_step", "horizonstream (recurrence: scalar, 4 key groups)", pass_, shape,
                                      step_bytes,
                                      _step(lambda *a: scalar(_with_env("HORIZONSTREAM_GLA_REC_GROUPS", "4",
                                                                        lambda: gla_step(*a)))())))
            if pass_ == "step":
                cases.append(("gla_step", "naive recurrence", pass_, shape, step_bytes,
                              _step(lambda *a: gla_step(*a, backend="reference"))))
            if fla is not None:
                cases.append(("gla_step", "fla fused_recurrent_gla", pass_, shape, step_bytes,
                              _step_fla(fla[1])))

    cases = [c for c in cases if keep(c[0], c[2], c[1])]
    if on_gpu:
        cases.sort(key=lambda c: _peer_last(c[1], c[2]))
    for i, (op, impl, pass_, shape, nbytes, make) in enumerate(cases, 1):
        progress(f"[{i}/{len(cases)}] {op} {pass_} {impl} {shape}")
        needs_grad = pass_ == "fwd+bwd"
        xs = _gla_inputs(shape, dtype, device, requires_grad=needs_grad)
        if pass_ == "step stream":  # one call per state, each state its own buffer
            fn = [make(xs, shape, device) for _ in range(_stream_states(shape, device))]
        else:
            fn = make(xs) if not pass_.startswith("step") else make(xs, shape, device)
        with torch.set_grad_enabled(needs_grad):
            if pass_ == "step stream":
                ms = time_ms_stream(fn, device)
            elif pass_ == "step graph":
                ms = time_ms_graph(fn, device)
            else:
                ms = time_ms(fn, device)
        if ms is None:
            progress(f"    skipped: {impl} cannot be captured in a CUDA graph")
            continue
        B, T = shape[0], shape[1]
        gbs = nbytes / (ms * 1e-3) / 1e9
        tflops = _flops(op, pass_, shape) / (ms * 1e-3) / 1e12
        report.rows.append(asdict(Row(op, impl, pass_, tuple(shape), report.dtype, ms, tflops,
                                      B * T / (ms * 1e-3), gbs, gbs / bw)))
        progress(f"    {ms:.4f} ms  {tflops:.2f} TFLOP/s  {gbs:.0f} GB/s")
        if checkpoint is not None:
            checkpoint(report)
        del xs, fn
        if device.type == "cuda":
            torch.cuda.empty_cache()
    if "local_attention" in suites:
        _run_local_attention(report, device, dtype, bw, itemsize, progress, checkpoint, la_shapes, keep)
    if "gated_delta" in suites:
        _run_gated_delta(report, device, dtype, bw, itemsize, full, progress, checkpoint, keep)
    report.speedups = _speedups(report.rows)
    return report


def _run_local_attention(report, device, dtype, bw, itemsize, progress, checkpoint=None, shapes=None,
                         keep=lambda op, pass_, impl: True):
    from . import bench_local_attention as bla

    cases = [c for c in bla.cases(device, dtype) if keep("local_attention", c.pass_, c.impl)]
    if shapes:
        known = {tuple(c.shape) for c in cases}
        unknown = [s for s in shapes if tuple(s) not in known]
        if unknown:
            raise ValueError(f"--la-shape: no local_attention case of shape {unknown}; the cases are {sorted(known)}")
        cases = [c for c in cases if tuple(c.shape) in {tuple(s) for s in shapes}]
    for i, case in enumerate(cases, 1):
        progress(f"[{i}/{len(cases)}] {case.name} {case.pass_} {case.impl} {case.shape}")
        xs = bla.inputs_for(case, device, dtype)
        fn = case.make(xs)
        with torch.set_grad_enabled(case.pass_ == "fwd+bwd"):
            ms = time_ms(fn, device)
        q, k = xs[0], xs[1]
        nbytes = (2 * q.numel() + 2 * k.numel()) * itemsize  # q, k, v read; o written
        if case.pass_ == "fwd+bwd":
            nbytes *= 3
        gbs = nbytes / (ms * 1e-3) / 1e9
        report.rows.append(asdict(Row(case.name, case.impl, case.pass_, tuple(case.shape), report.dtype,
                                      ms, bla.flops(case) / (ms * 1e-3) / 1e12,
                                      q.shape[1] / (ms * 1e-3), gbs, gbs / bw)))
        progress(f"    {ms:.4f} ms  {report.rows[-1]['tflops']:.2f} TFLOP/s")
        if checkpoint is not None:
            checkpoint(report)
        del xs, fn
        if device.type == "cuda":
            torch.cuda.empty_cache()


# --- gated delta rule (kernels.md §2): ours against fla's chunk_kda --------------------------
# (B, T, H, K, V). On the GPU: the release's stream shape (one sequence of 35490 tokens) and
# a training batch; on the CPU the shapes of the CPU notes.
GD_GPU_SHAPES = [(1, 35490, 16, 64, 64), (8, 2048, 16, 64, 64)]
GD_CPU_SHAPES = [(1, 2048, 4, 64, 64), (1, 8192, 4, 64, 64)]
# The plain-PyTorch chunked form takes seconds per call on the CPU: without --full it is
# only timed up to this many tokens (with --full at every CPU shape).
TWO_OP_PREPARE_ROW = "horizonstream (two-op prepare)"  # forward only: the backward is the default's
PREPARE_BWD_ROW = "horizonstream (bwd: scalar prepare backward)"  # fwd+bwd only: the forward is the default's
RECOMPUTING_BWD_ROW = "horizonstream (bwd: recomputed scratch)"  # fwd+bwd only: the forward is the default's
# fp32: the in-op preparation as its own pass before the compact transform
# (HORIZONSTREAM_GD_FUSED_PREPARE32=off; the default since run 38 does it inside the transform;
# forward only: calls with gradients keep the prepare op), and that with the staged loads too
# (the default until run 38)
SEPARATE_PREPARE32_ROW = "horizonstream (fp32 separate prepare)"
STAGED_SEPARATE32_ROW = "horizonstream (fp32 staged loads + separate prepare)"
FORWARD_ONLY_ROWS = (TWO_OP_PREPARE_ROW, SEPARATE_PREPARE32_ROW, STAGED_SEPARATE32_ROW)
GD_CPU_REFERENCE_MAX_TOKENS = 2048


def _gated_delta_inputs(shape, dtype, device, requires_grad=False, seed=0):
    """q, k, v, raw gate input g, β ∈ (0, 1) in `dtype`; A_log, dt_bias in fp32 with the usual
    KDA initialisation (exp(A_log) ∈ [1, 16], softplus(dt_bias) log-uniform in [1e-3, 1e-1]),
    so that the in-op gate −exp(A_log)·softplus(g + dt_bias) spans weak to strong decay."""
    B, T, H, K, V = shape
    gen = torch.Generator(device=device).manual_seed(seed)
    r = lambda *s: torch.randn(*s, device=device, generator=gen)  # noqa: E731
    q, k, v, g = r(B, T, H, K).to(dtype), r(B, T, H, K).to(dtype), r(B, T, H, V).to(dtype), r(B, T, H, K).to(dtype)
    beta = torch.sigmoid(r(B, T, H)).to(dtype)
    A_log = torch.empty(H, device=device).uniform_(1, 16, generator=gen).log()
    dt = torch.exp(torch.empty(H * K, device=device).uniform_(0, 1, generator=gen) * (2 * 2.302585) - 3 * 2.302585)
    dt_bias = dt + torch.log(-torch.expm1(-dt))  # softplus⁻¹(dt)
    xs = [q, k, v, g, beta, A_log, dt_bias]
    if requires_grad:
        xs = [x.requires_grad_() for x in xs]
    return xs


def _gd_flops(pass_: str, shape) -> float:
    """Useful FLOPs of the chunked form (C = 64) per token and head: 6·K·V for reading the
    state twice (W, O) and writing it, 4·C·K for the two decayed pair products (K Kᵀ, Q Kᵀ),
    4·C·V for the triangular solve U = P⁻¹R and A·U; the backward counts twice the forward."""
    B, T, H, K, V = shape
    fwd = B * T * H * (6 * K * V + 4 * CHUNK * K + 4 * CHUNK * V)
    return fwd * (3 if pass_ == "fwd+bwd" else 1)


def _gd_bytes(pass_: str, shape, itemsize) -> int:
    B, T, H, K, V = shape
    fwd = B * T * H * (3 * K + 2 * V + 1) * itemsize  # q, k, g, v, β read; o written
    if pass_ == "fwd":
        return fwd
    return fwd + B * T * H * (6 * K + 4 * V + 2) * itemsize  # + inputs, do read; grads written


def _load_fla_kda(device: torch.device):
    if device.type != "cuda":
        return None
    try:
        from fla.ops.kda import chunk_kda
    except Exception:  # fla absent, too old for KDA, or broken: its rows are skipped
        return None
    return chunk_kda


def _run_gated_delta(report, device, dtype, bw, itemsize, full, progress, checkpoint=None,
                     keep=lambda op, pass_, impl: True):
    from .gated_delta import chunk_gated_delta, fused_recurrent_gated_delta
    from .reference.gated_delta import chunk_gated_delta_reference, naive_recurrent_gated_delta

    on_gpu = device.type == "cuda"
    shapes = GD_GPU_SHAPES if on_gpu else GD_CPU_SHAPES
    ours = _extension.kernel_for("horizonstream::chunk_gated_delta_fwd", device)
    token = _extension.kernel_for("horizonstream::gated_delta_fwd", device)
    fla_kda = _load_fla_kda(device)
    if not ours:
        progress(f"note: this build has no chunk_gated_delta kernel for {device}: its rows are skipped")
    if on_gpu and fla_kda is None:
        progress("note: fla.ops.kda.chunk_kda is not importable here: the fla rows are skipped")
    # every implementation gets the same in-op work: q/k L2 norm and the A_log/dt_bias gate
    # (fla's keywords, which ours accepts too: the same call for both)
    fla_kw = dict(use_qk_l2norm_in_kernel=True, use_gate_in_kernel=True)
    reference_kw = dict(use_qk_l2norm_in_kernel=True)  # the references apply A_log when given

    def call(fn, kw):
        return lambda q, k, v, g, b, A_log, dt_bias: fn(q, k, v, g, b, A_log=A_log, dt_bias=dt_bias, **kw)

    impls = []  # (impl name, callable, fits(shape), min_reps, *(env name, value) set for the whole step)
    if ours:
        impls.append(("horizonstream", call(chunk_gated_delta, fla_kw), lambda s: True, 3))
        if on_gpu:
            # A/B in one process: the TF32 state pass's width that the default (auto: 16 columns
            # when the (sequence, head) pairs are at most half the SMs) does not take at each
            # shape; the TF32 pass forced, since auto takes the bf16 one there for bf16, K = 64
            sms = torch.cuda.get_device_properties(device).multi_processor_count
            auto_narrow = lambda s: 2 * s[0] * s[2] <= sms  # noqa: E731
            tf32 = ("HORIZONSTREAM_GD_STATE", "tf32")
            tf32_32 = ("HORIZONSTREAM_GD_STATE32", "tf32")  # fp32 / fp16 inputs: not the split pass either
            impls.append(("horizonstream (TF32 state pass: 16-column tiles)", call(chunk_gated_delta, fla_kw),
                          lambda s: not auto_narrow(s), 3, tf32, tf32_32, ("HORIZONSTREAM_GD_STATE_COLS", "16")))
            impls.append(("horizonstream (TF32 state pass: 64-column tiles)", call(chunk_gated_delta, fla_kw),
                          auto_narrow, 3, tf32, tf32_32, ("HORIZONSTREAM_GD_STATE_COLS", "64")))
            # the compact prep layout (fp32 gates, 3 blocks per SM): auto's choice for fp32 inputs
            # since run 23, opt-in for the others; for fp32, the fp64-gate one beside it
            if dtype == torch.float32:
                impls.append(("horizonstream (fp64-gate prep)", call(chunk_gated_delta, fla_kw), lambda s: True, 3,
                              ("HORIZONSTREAM_GD_PREP", "fp64")))
            else:
                impls.append(("horizonstream (compact prep)", call(chunk_gated_delta, fla_kw), lambda s: True, 3,
                              ("HORIZONSTREAM_GD_PREP", "fp32")))
            if dtype == torch.bfloat16:  # the bf16 forward state pass (K = 64): auto takes it where narrow
                fits16 = lambda s: s[3] == 64 and s[4] % 16 == 0  # noqa: E731
                # the backward's two state passes on bf16 tensor cores (K = 64; auto takes them where
                # narrow) and on TF32 (auto's choice elsewhere), each where auto does not
                impls.append(("horizonstream (bwd: bf16 state passes)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and not auto_narrow(s), 3, ("HORIZONSTREAM_GD_BWD_STATES", "bf16")))
                impls.append(("horizonstream (bwd: TF32 state passes)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and auto_narrow(s), 3, ("HORIZONSTREAM_GD_BWD_STATES", "tf32")))
                # the fp64-gate UT transform beside the default bf16 one (K = 64)
                impls.append(("horizonstream (fp64 prep)", call(chunk_gated_delta, fla_kw),
                              lambda s: s[3] == 64 and s[4] % 8 == 0, 3, ("HORIZONSTREAM_GD_PREP", "fp64")))
                impls.append(("horizonstream (bf16 state pass)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and not auto_narrow(s), 3, ("HORIZONSTREAM_GD_STATE", "bf16")))
                impls.append(("horizonstream (TF32 state pass)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and auto_narrow(s), 3, ("HORIZONSTREAM_GD_STATE", "tf32")))
                # W and kdec written in bf16 for the bf16 state passes (where auto takes them)
                impls.append(("horizonstream (bf16 W, kdec)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and auto_narrow(s), 3, ("HORIZONSTREAM_GD_W16", "on")))
                # where the fused walk runs beside the transform: its blocks fewer than the SMs
                overlaps = lambda s: fits16(s) and s[0] * s[2] * s[4] // 16 < sms  # noqa: E731
                # the default output computed in the forward walk (since run 23), against the
                # output kernel after it; and the walk after the transform instead of beside it
                impls.append(("horizonstream (output kernel)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and auto_narrow(s), 3, ("HORIZONSTREAM_GD_FUSED_OUTPUT", "off")))
                impls.append(("horizonstream (walk after the transform)", call(chunk_gated_delta, fla_kw),
                              overlaps, 3, ("HORIZONSTREAM_GD_OVERLAP", "off")))
                # the overlapped kernels at the driver's shared-memory carveout (run 23's) instead of
                # the largest shared-memory configuration
                impls.append(("horizonstream (driver's carveout)", call(chunk_gated_delta, fla_kw),
                              overlaps, 3, ("HORIZONSTREAM_GD_CARVEOUT", "driver")))
                # the overlap's transform (1-D chunk-major grid, flags) with the walk after it: the
                # grid order and the flags timed without the concurrency (a diagnostic)
                impls.append(("horizonstream (overlap's transform, walk after)", call(chunk_gated_delta, fla_kw),
                              overlaps, 3, ("HORIZONSTREAM_GD_OVERLAP", "serial")))
                # the bf16 transform's solve along rows (auto's since run 26: by register tiles;
                # the same values)
                prep16 = lambda s: s[3] == 64 and s[4] % 8 == 0  # noqa: E731  (the bf16 transform's shapes)
                impls.append(("horizonstream (row solve)", call(chunk_gated_delta, fla_kw),
                              prep16, 3, ("HORIZONSTREAM_GD_SOLVE", "rows")))
                # the bf16 transform's off-diagonal solve blocks on tensor cores (not the same bits)
                impls.append(("horizonstream (mma solve)", call(chunk_gated_delta, fla_kw),
                              prep16, 3, ("HORIZONSTREAM_GD_SOLVE", "mma")))
                # the bf16 transform in 56.6 KB and 128 registers: 4 blocks per SM (the mma solve)
                impls.append(("horizonstream (4-block transform)", call(chunk_gated_delta, fla_kw),
                              prep16, 3, ("HORIZONSTREAM_GD_PREP16_BLOCKS", "4")))
                # the overlap's flags ordered by one release after the barrier (no fence a thread)
                impls.append(("horizonstream (one flag fence)", call(chunk_gated_delta, fla_kw),
                              overlaps, 3, ("HORIZONSTREAM_GD_FLAG_FENCE", "block")))
                # the fused walk with 32 value columns a block (two groups of 4 warps sharing the
                # chunk's tiles: half the walk's SMs and copies; V a multiple of 32)
                impls.append(("horizonstream (32-column walk)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits16(s) and auto_narrow(s) and s[4] % 32 == 0, 3,
                              ("HORIZONSTREAM_GD_WALK_COLUMNS", "32")))
                # the bf16 state passes with more copy stages in flight (where auto takes them)
                for stages in ("3", "4"):
                    impls.append((f"horizonstream (bf16 state passes: {stages} stages)",
                                  call(chunk_gated_delta, fla_kw), lambda s: fits16(s) and auto_narrow(s), 3,
                                  ("HORIZONSTREAM_GD_STATE16_STAGES", stages)))
            if dtype != torch.bfloat16:  # fp32 / fp16 inputs (K = 64): the state passes auto does not take
                fits_split = lambda s: s[3] == 64 and s[4] % 16 == 0  # noqa: E731
                impls.append(("horizonstream (bf16x3 state passes)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits_split(s) and not auto_narrow(s), 3, ("HORIZONSTREAM_GD_STATE32", "bf16x3")))
                impls.append(("horizonstream (3xTF32 state passes)", call(chunk_gated_delta, fla_kw),
                              lambda s: fits_split(s) and auto_narrow(s), 3, ("HORIZONSTREAM_GD_STATE32", "tf32")))
                # fp32 inputs: the split state pass after the compact transform instead of beside
                # it on flags (HORIZONSTREAM_GD_OVERLAP32, on by default since run 31, where the split
                # pass runs and its blocks are fewer than the SMs); the in-op preparation as its
                # own pass (inside the transform by default since run 38) and the split walk's
                # fused output (opt-in)
                if dtype == torch.float32:
                    overlaps32 = lambda s: fits_split(s) and auto_narrow(s) and s[0] * s[2] * s[4] // 16 < sms  # noqa: E731
                    impls.append(("horizonstream (fp32 no overlap)", call(chunk_gated_delta, fla_kw), overlaps32, 3,
                                  ("HORIZONSTREAM_GD_OVERLAP32", "off")))
                    impls.append((SEPARATE_PREPARE32_ROW, call(chunk_gated_delta, fla_kw), lambda s: s[3] == 64, 3,
                                  ("HORIZONSTREAM_GD_FUSED_PREPARE32", "off")))
                    splits = lambda s: fits_split(s) and auto_narrow(s)  # noqa: E731
                    impls.append(("horizonstream (fp32 fused output)", call(chunk_gated_delta, fla_kw), splits, 3,
                                  ("HORIZONSTREAM_GD_FUSED_OUTPUT32", "on")))
                    # the split walk's W and kdec through bf16 tiles, and the compact transform's W
                    # and U by 3xTF32 (the defaults until run 36; since: direct operands, bf16x3 W and U)
                    impls.append(("horizonstream (fp32 tiled operands)", call(chunk_gated_delta, fla_kw), splits, 3,
                                  ("HORIZONSTREAM_GD_SPLIT_OPERANDS", "tiles")))
                    impls.append(("horizonstream (fp32 tf32x3 W and U)", call(chunk_gated_delta, fla_kw),
                                  lambda s: True, 3, ("HORIZONSTREAM_GD_COMPACT_WU", "tf32x3")))
                    # the output kernel's products by 3xTF32 from scalar loads instead of bf16x3
                    # from split tiles (HORIZONSTREAM_GD_OUTPUT32; K = 64, V a multiple of 4)
                    impls.append(("horizonstream (fp32 tf32x3 output)", call(chunk_gated_delta, fla_kw),
                                  lambda s: s[3] == 64 and s[4] % 4 == 0, 3, ("HORIZONSTREAM_GD_OUTPUT32", "tf32x3")))
                    # the compact transform's k, q and g tiles through registers instead of by
                    # cp.async (HORIZONSTREAM_GD_COMPACT_LOADS=sync; async is the default since run
                    # 38), alone and with the preparation's own pass (the default before run 38)
                    impls.append(("horizonstream (fp32 staged loads)", call(chunk_gated_delta, fla_kw),
                                  lambda s: True, 3, ("HORIZONSTREAM_GD_COMPACT_LOADS", "sync")))
                    impls.append((STAGED_SEPARATE32_ROW, call(chunk_gated_delta, fla_kw), lambda s: s[3] == 64, 3,
                                  ("HORIZONSTREAM_GD_COMPACT_LOADS", "sync"), ("HORIZONSTREAM_GD_FUSED_PREPARE32", "off")))
                # the fp32-gate transforms' solve along rows (auto's since run 28: by register
                # tiles; the same values)
                impls.append(("horizonstream (row solve)", call(chunk_gated_delta, fla_kw), lambda s: True, 3,
                              ("HORIZONSTREAM_GD_SOLVE", "rows")))
            # the in-op norm and gate as a separate pass before the transform (the default,
            # HORIZONSTREAM_GD_FUSED_PREPARE=on, fuses it for calls without gradients; a
            # forward-only row)
            impls.append((TWO_OP_PREPARE_ROW, call(chunk_gated_delta, fla_kw), lambda s: True, 3,
                          ("HORIZONSTREAM_GD_FUSED_PREPARE", "off")))
            # the in-op norm and gate's backward with a warp per row (the default at K = 64 is
            # vec4, a half-warp per row)
            impls.append((PREPARE_BWD_ROW, call(chunk_gated_delta, fla_kw), lambda s: s[3] == 64, 3,
                          ("HORIZONSTREAM_GD_PREPARE_BWD", "scalar")))
            # the backward recomputing the UT transform and the forward walk instead of reading the
            # forward's saved scratch (the default, HORIZONSTREAM_GD_SAVE_SCRATCH=on, since run 29)
            impls.append((RECOMPUTING_BWD_ROW, call(chunk_gated_delta, fla_kw), lambda s: True, 3,
                          ("HORIZONSTREAM_GD_SAVE_SCRATCH", "off")))
            # the backward's two state passes one after the other on one stream (auto: side by side)
            impls.append(("horizonstream (bwd: one stream)", call(chunk_gated_delta, fla_kw), lambda s: True, 3,
                          ("HORIZONSTREAM_GD_BWD_STREAMS", "1")))
    if token:
        impls.append(("horizonstream token recurrence", call(fused_recurrent_gated_delta, fla_kw),
                      lambda s: True, 3))
    if fla_kda is not None:
        impls.append(("fla chunk_kda", call(fla_kda, fla_kw), lambda s: True, 3))
    if on_gpu:
        ref_fits = lambda s: False  # noqa: E731  (as in the gla suite: device time goes to the peers)
    else:
        ref_fits = lambda s: full or s[0] * s[1] <= GD_CPU_REFERENCE_MAX_TOKENS  # noqa: E731
    impls.append(("torch chunked (reference)", call(chunk_gated_delta_reference, reference_kw), ref_fits, 1))
    cases = []
    for shape in shapes:
        for name, fn, fits, reps, *env in impls:
            if fits(shape):
                if name not in (PREPARE_BWD_ROW, RECOMPUTING_BWD_ROW):
                    cases.append((name, fn, "fwd", shape, reps, env))
                # the token recurrence's backward is the chunked one: on a GPU its fwd+bwd row
                # would only repeat that timing
                if not (on_gpu and name == "horizonstream token recurrence") and name not in FORWARD_ONLY_ROWS:
                    cases.append((name, fn, "fwd+bwd", shape, reps, env))
        if shape[0] * shape[1] <= NAIVE_MAX_TOKENS and not on_gpu:
            cases.append(("naive recurrence", call(naive_recurrent_gated_delta, reference_kw), "fwd", shape, 1, []))
    cases = [c for c in cases if keep("chunk_gated_delta", c[2], c[0])]
    if on_gpu:
        cases.sort(key=lambda c: _peer_last(c[0], c[2]))
    for i, (impl, fn, pass_, shape, reps, env) in enumerate(cases, 1):
        progress(f"[{i}/{len(cases)}] chunk_gated_delta {pass_} {impl} {shape}")
        needs_grad = pass_ == "fwd+bwd"
        xs = _gated_delta_inputs(shape, dtype, device, requires_grad=needs_grad)
        run_once = _fwd_bwd(fn)(xs) if needs_grad else (lambda fn=fn, xs=xs: fn(*xs))
        for name_value in env:  # set for the whole step: the backward's state pass reads them too
            run_once = _with_env(*name_value, run_once)
        with torch.set_grad_enabled(needs_grad):
            ms = time_ms(run_once, device, min_reps=reps)
        B, T = shape[0], shape[1]

        def add_row(name, ms):
            gbs = _gd_bytes(pass_, shape, itemsize) / (ms * 1e-3) / 1e9
            report.rows.append(asdict(Row("chunk_gated_delta", name, pass_, tuple(shape), report.dtype, ms,
                                          _gd_flops(pass_, shape) / (ms * 1e-3) / 1e12,
                                          B * T / (ms * 1e-3), gbs, gbs / bw)))
            return gbs

        gbs = add_row(impl, ms)
        progress(f"    {ms:.4f} ms  {report.rows[-1]['tflops']:.2f} TFLOP/s  {gbs:.0f} GB/s")
        # the defaults and fla also replayed from a CUDA graph: the GPU's time without the host's
        # launches between kernels. Why: fla's eager fwd+bwd at (8, 2048) moved from 2.8 to 6.8 ms
        # between machines (runs 23–27) while ours moved by 5%, the mark of a call the host's
        # launch rate bounds. (Under capture our forward runs the walk after the transform: the
        # overlap is never captured, see HORIZONSTREAM_GD_OVERLAP.)
        if on_gpu and impl in ("horizonstream", "fla chunk_kda"):
            with torch.set_grad_enabled(needs_grad):
                ms_graph = time_ms_graph(run_once, device)
            if ms_graph is None:
                progress("    (not capturable in a CUDA graph)")
            else:
                add_row(impl + GRAPH_SUFFIX, ms_graph)
                progress(f"    {ms_graph:.4f} ms from a CUDA graph")
        if checkpoint is not None:
            checkpoint(report)
        del xs, run_once
        if on_gpu:
            torch.cuda.empty_cache()


def _peer_last(impl: str, pass_: str) -> int:
    """Order of the GPU rows (a stable sort key): ours first, then fla's forward rows, then
    fla's backward rows. fla's first call of each kernel autotunes (minutes on a cold Triton
    cache), so a suite cut by its time limit keeps every row of ours and as many of the
    forward ratios, the tightest bars, as it reached."""
    if not impl.startswith("fla"):
        return 0
    return 2 if pass_ == "fwd+bwd" else 1


def _fwd_bwd(fn):
    """xs → a call that runs fn(*xs) and back-propagates a fixed random do (the output has
    the shape of v = xs[2]) into every leaf."""
    def make(xs):
        do = torch.randn_like(xs[2])

        def step():
            for x in xs:
                x.grad = None
            o, _ = fn(*xs)
            o.backward(do)

        return step

    return make


def _step(fn):
    def make(xs, shape, device):
        B, T, H, K, V = shape
        state = torch.zeros(B, H, K, V, device=device)
        return lambda: fn(*xs, state)

    return make


def _step_fla(fla_fused_recurrent_gla):
    def make(xs, shape, device):
        B, T, H, K, V = shape
        state = torch.zeros(B, H, K, V, device=device)
        return lambda: fla_fused_recurrent_gla(*xs, initial_state=state, output_final_state=True)

    return make


GRAPH_SUFFIX = " [CUDA graph]"


def _speedups(rows) -> dict:
    """horizonstream's time against every other implementation of the same op, pass, shape;
    rows timed from a CUDA graph (GRAPH_SUFFIX) against ours timed so."""
    def mode(impl):
        return GRAPH_SUFFIX if impl.endswith(GRAPH_SUFFIX) else ""

    ours = {(r["op"], r["pass_"], tuple(r["shape"]), mode(r["impl"])): r["ms"] for r in rows
            if r["impl"] == "horizonstream" + mode(r["impl"])}
    out = {}
    for r in rows:
        key = (r["op"], r["pass_"], tuple(r["shape"]), mode(r["impl"]))
        if r["impl"] != "horizonstream" + key[3] and key in ours:
            out[f"{r['op']} {r['pass_']} {tuple(r['shape'])} vs {r['impl']}"] = r["ms"] / ours[key]
    return out


def format_table(report: Report) -> str:
    head = f"{'op':<20} {'pass':<8} {'implementation':<30} {'shape':<24} {'ms':>10} {'TFLOP/s':>8} {'Mtok/s':>9} {'GB/s':>8} {'floor':>7}"
    lines = [
        f"device: {report.device_name} | dtype {report.dtype} | torch {report.torch_version} | "
        f"copy bandwidth {report.copy_bandwidth_gbs:.1f} GB/s",
        head,
        "-" * len(head),
    ]
    for r in report.rows:
        lines.append(
            f"{r['op']:<20} {r['pass_']:<8} {r['impl']:<30} {str(tuple(r['shape'])):<24} "
            f"{r['ms']:>10.3f} {r['tflops']:>8.3f} {r['tokens_per_s'] / 1e6:>9.3f} {r['gbytes_per_s']:>8.2f} "
            f"{100 * r['floor_fraction']:>6.1f}%"
        )
    if report.speedups:
        lines.append("")
        lines.append("speed-up of horizonstream (other time / ours):")
        for name, x in report.speedups.items():
            lines.append(f"  {name}: {x:.2f}x")
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="horizonstream-bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (cuda when this build has CUDA kernels)")
    parser.add_argument("--dtype", default=None, choices=["float32", "bfloat16", "float16"],
                        help="input dtype (default: float32 on CPU, bfloat16 on CUDA)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's setting)")
    parser.add_argument("--full", action="store_true", help="also the large CPU shapes (minutes)")
    parser.add_argument("--json", default="horizonstream-bench.json", help="where to write the results")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--no-sweep", action="store_true",
                        help="GPU: only the four shapes of kernels.md §8, not the B=1 T sweep")
    parser.add_argument("--suite", default="all", choices=["all", "gla", "local_attention", "gated_delta"],
                        help="which ops to time (local_attention shapes are (frames, tokens per frame, window, H, D); "
                             "gated_delta times the report's one dtype: run it with --dtype float32 and bfloat16)")
    parser.add_argument("--la-shape", action="append", default=None, metavar="F,P,W,H,D",
                        type=lambda text: tuple(int(x) for x in text.split(",")),
                        help="local_attention: time only this shape (repeatable; default: all)")
    parser.add_argument("--skip", default=None, metavar="REGEX",
                        help="do not time the rows whose 'op pass implementation' matches REGEX (case-sensitive) "
                             "(e.g. 'tf32|128-key|warps' for the A/B variant rows, '^chunk_gla|^fused' "
                             "for the gla suite's step rows only)")
    args = parser.parse_args(argv)

    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() and _extension.has_cuda_kernels() else "cpu")
    else:
        device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype) if args.dtype else (torch.bfloat16 if device.type == "cuda" else torch.float32)
    if not _extension.kernel_for("horizonstream::chunk_gla_fwd", device):
        print(f"note: this build has no horizonstream kernel for {device}; timing the baselines only",
              file=sys.stderr)
    progress = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    suites = ("gla", "local_attention", "gated_delta") if args.suite == "all" else (args.suite,)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)

    def write(rep: Report) -> None:
        rep.speedups = _speedups(rep.rows)
        with open(args.json, "w") as f:
            json.dump(asdict(rep), f, indent=2)

    report = run(device, dtype, args.full, progress, suites, checkpoint=write, sweep=not args.no_sweep,
                 la_shapes=args.la_shape, skip=args.skip)
    print(format_table(report))
    write(report)
    print(f"\nresults written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
