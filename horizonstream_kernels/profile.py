"""Per-kernel time of our ops: `python -m horizonstream_kernels.profile`.

The benchmark CLI (`horizonstream_kernels.bench`) says how fast an op is; this says where its
time goes. torch.profiler records every kernel that one call of an op launches (after a
warm-up), and the table lists each kernel's device time per call, its share of the op, and
the count of launches. On the CPU the same table lists the op's top-level CPU events. The
header line of each case also gives the wall time per call of back-to-back calls. A wall
time well above the summed kernel time means the host side (Python checks, plan building,
launches) is what the op waits on.

    python -m horizonstream_kernels.profile --device cuda --json profile.json
    python -m horizonstream_kernels.profile --device cuda --only chunk_gla --dtype float32

Cases: chunk_gla, chunk_gated_delta (release flags) and local_attention at the shapes of
their performance bars, forward and forward+backward each.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from typing import Callable, Dict, List, Tuple

import torch

from . import _extension

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def _gla_case(shape, dtype, device):
    from .bench import _gla_inputs
    from .gla import chunk_gla

    xs = _gla_inputs(shape, dtype, device, requires_grad=True)
    return lambda: chunk_gla(*xs)[0], xs


def _gated_delta_case(shape, dtype, device):
    from .bench import _gated_delta_inputs
    from .gated_delta import chunk_gated_delta

    xs = _gated_delta_inputs(shape, dtype, device, requires_grad=True)
    q, k, v, g, beta, A_log, dt_bias = xs
    fn = lambda: chunk_gated_delta(q, k, v, g, beta, A_log=A_log, dt_bias=dt_bias,  # noqa: E731
                                   use_qk_l2norm_in_kernel=True)[0]
    return fn, xs


def _local_attention_case(shape, dtype, device):
    from .bench_local_attention import _layout, _ours

    xs, kw, _ = _layout(shape, device, dtype, requires_grad=True)
    return lambda: _ours(xs, kw), xs


def _cases(on_gpu: bool) -> List[Tuple[str, tuple, Callable]]:
    """(op, shape, builder): on the GPU every chunk_gla bar shape (bench.GPU_SHAPES: the
    K = V = 128 ones included, whose backward is the widest gap to fla), the gated delta
    shapes (GD_GPU_SHAPES) and the first and long-sequence local attention shapes
    (bench_local_attention.GPU_SHAPES); their first CPU shape on the CPU."""
    from . import bench, bench_local_attention as bla

    if on_gpu:
        picks = [("chunk_gla", s, _gla_case) for s in bench.GPU_SHAPES]
        picks += [("chunk_gated_delta", s, _gated_delta_case) for s in bench.GD_GPU_SHAPES]
        picks += [("local_attention", s, _local_attention_case) for s in (bla.GPU_SHAPES[0], bla.GPU_SHAPES[2])]
        return picks
    return [("chunk_gla", bench.CPU_SHAPES[0], _gla_case),
            ("chunk_gated_delta", bench.GD_CPU_SHAPES[0], _gated_delta_case),
            ("local_attention", bla.CPU_SHAPES[0], _local_attention_case)]


def wall_ms(fn: Callable[[], None], device: torch.device, reps: int = 5) -> float:
    """Wall-clock ms per call, synchronised: above the summed kernel time when the host
    (Python, argument checks, plan building, launches) is slower than the GPU."""
    import time

    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) / reps * 1e3


def profile_call(fn: Callable[[], None], device: torch.device, reps: int = 3) -> Dict[str, dict]:
    """{kernel (or CPU op) name: {"us": device µs per call, "count": launches per call}} of
    `fn`, over `reps` profiled calls after two warm-up calls."""
    for _ in range(2):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities) as prof:
        for _ in range(reps):
            fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    totals: Dict[str, dict] = defaultdict(lambda: {"us": 0.0, "count": 0})
    for ev in prof.events():
        if device.type == "cuda":
            if ev.device_type != torch.autograd.DeviceType.CUDA:
                continue
            us = ev.device_time
        else:
            if ev.cpu_parent is not None:  # top-level CPU events only
                continue
            us = ev.cpu_time_total
        totals[ev.name]["us"] += us / reps
        totals[ev.name]["count"] += 1
    for v in totals.values():
        v["count"] = v["count"] // reps
    return dict(totals)


def _short(name: str, width: int = 90) -> str:
    name = name.replace("horizonstream::", "").replace("(anonymous namespace)::", "")
    return name if len(name) <= width else name[: width - 1] + "…"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m horizonstream_kernels.profile", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default=None, choices=sorted(DTYPES), help="default: bfloat16 on CUDA, float32 on the CPU")
    p.add_argument("--only", default=None, help="profile only this op (chunk_gla, chunk_gated_delta, local_attention)")
    p.add_argument("--top", type=int, default=12, help="kernels listed per case")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device is available")
    dtype = DTYPES[args.dtype] if args.dtype else (torch.bfloat16 if device.type == "cuda" else torch.float32)
    cases = _cases(device.type == "cuda")
    if args.only:
        cases = [c for c in cases if c[0] == args.only]
        if not cases:
            p.error(f"--only: no case named {args.only!r}")
    out = {"device": str(device), "dtype": str(dtype).replace("torch.", ""),
           "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "torch": torch.__version__, "extension": _extension.extension_loaded(), "cases": []}
    for op, shape, build in cases:
        fn, xs = build(shape, dtype, device)
        do = None

        def fwd_bwd():
            nonlocal do
            for x in xs:
                x.grad = None
            o = fn()
            if do is None:
                do = torch.randn_like(o)
            o.backward(do)

        for pass_, call in (("fwd", lambda: fn()), ("fwd+bwd", fwd_bwd)):
            with torch.set_grad_enabled(pass_ == "fwd+bwd"):
                kernels = profile_call(call, device)
                wall = wall_ms(call, device)
            total = sum(v["us"] for v in kernels.values())
            ranked = sorted(kernels.items(), key=lambda kv: -kv[1]["us"])
            print(f"\n{op} {pass_} {shape} {out['dtype']}: {total / 1000:.3f} ms of "
                  f"{'device' if device.type == 'cuda' else 'CPU'} time per call, "
                  f"{wall:.3f} ms wall per call back to back", flush=True)
            for name, v in ranked[: args.top]:
                share = v["us"] / total if total else 0.0
                print(f"  {v['us'] / 1000:9.3f} ms {share:6.1%} ×{v['count']:<3d} {_short(name)}", flush=True)
            out["cases"].append({"op": op, "pass": pass_, "shape": list(shape), "total_ms": total / 1000,
                                 "wall_ms": wall,
                                 "kernels": [{"name": n, "ms": v["us"] / 1000, "count": v["count"]} for n, v in ranked]})
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(out, f, indent=1)
        fn = xs = None  # the next case allocates afresh
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return 0


if __name__ == "__main__":
    sys.exit(main())
