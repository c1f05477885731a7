"""Memory and time of a StreamSession against stream length.

    python -m horizonstream.bench --device cpu --preset tiny --size 126x70 --frames 200,1000,2000 \
        --dtype fp32,bf16 --json benchmarks/results/model_tiny_cpu.json
    python -m horizonstream.bench --device cuda --preset release --size 518x154 \
        --frames 200,1000,5000 --dtype fp32,bf16 --json benchmarks/results/model_release_h100.json

Random weights (`HorizonStream.from_preset`). Frames are drawn once (a pool of 16 random
frames on the device, cycled) and pushed `chunk` at a time; outputs are dropped as they
come, as a caller that streams them to disk would. Per run: frames/s, ms per frame (all
frames, the steady state after the first chunk, the first and last 10 % of the steady
state) and peak memory — on CUDA `torch.cuda.max_memory_allocated` (reset before each
run), on the CPU the peak resident set (VmHWM, reset through /proc/self/clear_refs) of a
fresh process per run (warm-up included; it counts the weights, the allocator's cache,
the Python heap and the torch runtime; glibc's mmap threshold is fixed at 64 KiB in that
process so that its RSS follows live memory) — plus the session's `state_bytes()`. CUDA timings synchronise the
device before every clock read. `--one-stream` streams only the longest length and reports
the shorter ones from that same stream, as it stood when that many frames were complete
(each such row says so in "measured_as").
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from typing import Dict, List

import torch

from .model import HorizonStream
from .session import StreamSession

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def _parse_size(text: str):
    m = re.fullmatch(r"(\d+)x(\d+)", text)
    if not m:
        raise argparse.ArgumentTypeError(f"--size must be WIDTHxHEIGHT (e.g. 518x154), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _ints(text: str) -> List[int]:
    try:
        out = [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"expected positive ints, got {text!r}")
    return out


def _rss_reset() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _rss_peak() -> int:
    with open("/proc/self/status") as f:
        return int(re.search(r"VmHWM:\s+(\d+)", f.read()).group(1)) * 1024


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median(xs):
    xs = sorted(xs)
    if not xs:
        return None
    m = len(xs) // 2
    return xs[m] if len(xs) % 2 else 0.5 * (xs[m - 1] + xs[m])


def _peak_bytes(device, mem_kind) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    if mem_kind.startswith("VmHWM"):
        return _rss_peak()
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _summarize(n_frames, marks, peak, mem_kind, state_bytes) -> Dict:
    """The measurements of one stream (or of a prefix of one) from its (frames completed,
    seconds) marks, one per push, and its peak memory."""
    done, total = marks[-1]
    # steady state: after the first chunk; first / last 10 % of it by completed frames
    first_done, first_t = marks[0]
    steady = [(f - first_done, t - first_t) for f, t in marks[1:]]

    def rate(lo_frac, hi_frac):
        if not steady or steady[-1][0] == 0:
            return None
        n_st = steady[-1][0]
        lo = max([m for m in [(0, 0.0)] + steady if m[0] <= lo_frac * n_st], key=lambda m: m[0])
        hi = min([m for m in steady if m[0] >= hi_frac * n_st], key=lambda m: m[0])
        return 1e3 * (hi[1] - lo[1]) / max(1, hi[0] - lo[0])

    blocks = [rate(k / 10, (k + 1) / 10) for k in range(10)] if steady and steady[-1][0] >= 10 else []
    blocks = [b for b in blocks if b is not None]
    return {
        "frames": n_frames, "frames_completed": done, "seconds": total,
        "fps": done / total, "ms_per_frame": 1e3 * total / done,
        "ms_per_frame_first_chunk": 1e3 * first_t / max(1, first_done),
        "ms_per_frame_steady": rate(0.0, 1.0),
        "ms_per_frame_steady_first_10pct": rate(0.0, 0.1),
        "ms_per_frame_steady_last_10pct": rate(0.9, 1.0),
        # the steady state cut in 10 blocks of frames; their median ignores the bursts in
        # which other processes take the cores (a shared CI machine)
        "ms_per_frame_steady_blocks": blocks,
        "ms_per_frame_steady_median_block": _median(blocks),
        "peak_memory_bytes": peak, "memory_measure": mem_kind,
        "state_bytes": state_bytes,
    }


def run_stream(model, device, n_frames, size, dtype, window, chunk, pool, prefixes=(), on_prefix=None) -> Dict:
    """Streams n_frames through a fresh session; returns the run's measurements.

    prefixes: shorter stream lengths to report from this same stream (key "prefixes", one
    entry each): the measurements up to the first push after which that many frames are
    complete (so "frames_completed" may pass the length by less than a chunk), with the
    peak memory reached by then. The stream is not flushed at a prefix. on_prefix(entry) is
    called as each is taken (a run cut by a time limit keeps them)."""
    W, H = size
    session = StreamSession(model, window=window, chunk=chunk, dtype=dtype)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        mem_kind = "torch.cuda.max_memory_allocated"
    else:
        mem_kind = "VmHWM (peak RSS) after clear_refs" if _rss_reset() else "ru_maxrss (not resettable)"
    pending = sorted(n for n in set(prefixes) if 0 < n < n_frames)
    snapshots = []
    marks = []  # (frames completed, seconds since start)
    done = 0
    _sync(device)
    t0 = time.perf_counter()
    pushed = 0
    while pushed < n_frames:
        n = min(window if pushed == 0 else chunk, n_frames - pushed)
        idx = torch.arange(pushed, pushed + n, device=device) % pool.shape[0]
        out = session.push(pool[idx])
        pushed += n
        done += len(out)
        del out
        _sync(device)
        marks.append((done, time.perf_counter() - t0))
        while pending and done >= pending[0]:
            snap = _summarize(pending.pop(0), list(marks), _peak_bytes(device, mem_kind), mem_kind,
                              session.state_bytes())
            snap["measured_as"] = f"prefix of one {n_frames}-frame stream"
            snapshots.append(snap)
            if on_prefix is not None:
                on_prefix(dict(snap))
    out = session.flush()
    done += len(out)
    del out
    _sync(device)
    marks.append((done, time.perf_counter() - t0))
    result = _summarize(n_frames, marks, _peak_bytes(device, mem_kind), mem_kind, session.state_bytes())
    result["prefixes"] = snapshots
    return result


def _build(args, device):
    """The random-weight model and a pool of 16 random frames on `device`."""
    torch.manual_seed(args.seed)
    model = HorizonStream.from_preset(args.preset, device=device, backend=args.backend)
    model.set_backend(attention=args.attention_backend, temporal=args.temporal_backend)
    model.agg_regator.frames_per_call = args.frames_per_call
    model.eval()
    W, H = args.size
    g = torch.Generator(device="cpu").manual_seed(args.seed)
    pool = torch.rand(16, 3, H, W, generator=g).to(device)
    return model, pool


def _isolated_run(args, n_frames: int, dtype_name: str, prefixes=()) -> Dict:
    """One CPU measurement in a fresh process: the peak RSS of a process that ran an earlier,
    different run would otherwise carry that run's allocator high-water mark."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model, pool = _build(args, device)
    dt = DTYPES[dtype_name]
    run_stream(model, device, args.window + 2 * args.chunk, args.size, dt, args.window, args.chunk, pool)
    return run_stream(model, device, n_frames, args.size, dt, args.window, args.chunk, pool, prefixes)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m horizonstream.bench", description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--preset", default="tiny", choices=["tiny", "release", "paper"])
    p.add_argument("--size", type=_parse_size, default=(126, 70), help="WIDTHxHEIGHT, multiples of 14")
    p.add_argument("--dtype", default="fp32", help="comma list of fp32, bf16, fp16 (autocast)")
    p.add_argument("--frames", type=_ints, default=[200, 1000, 2000], help="comma list of stream lengths")
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--chunk", type=int, default=21, help="frames per chunk after the first (1: frame by frame)")
    p.add_argument("--backend", default="auto", choices=["auto", "reference"],
                   help="op implementation: compiled kernels (auto) or the plain-PyTorch references")
    p.add_argument("--attention-backend", default=None, choices=["auto", "reference"],
                   help="override --backend for the local_attention calls")
    p.add_argument("--temporal-backend", default=None, choices=["auto", "reference"],
                   help="override --backend for the temporal recurrences")
    p.add_argument("--frames-per-call", type=int, default=None,
                   help="query frames per local_attention call (default: a whole chunk; 1 with --backend reference)")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--in-process", action="store_true",
                   help="CPU: run every measurement in this process (default: a fresh process each)")
    p.add_argument("--one-stream", action="store_true",
                   help="stream only the longest length; report the shorter ones as its prefixes "
                        "(time and peak memory up to that point; saves the device time of the short runs)")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)

    dtypes = []
    for name in args.dtype.split(","):
        if name not in DTYPES:
            p.error(f"--dtype: unknown {name!r}; choose from {sorted(DTYPES)}")
        dtypes.append(name)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device is available")
    if args.threads:
        torch.set_num_threads(args.threads)
    model, pool = _build(args, device)
    W, H = args.size
    isolate = device.type == "cpu" and not args.in_process

    def write(result) -> None:
        if not args.json:
            return
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json + ".part", "w") as f:
            json.dump(result, f, indent=2)
        os.replace(args.json + ".part", args.json)

    machine = {
        "platform": platform.platform(), "python": sys.version.split()[0], "torch": torch.__version__,
        "cpu_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(), "processor": platform.processor(),
    }
    if device.type == "cuda":
        machine["gpu"] = torch.cuda.get_device_name(device)
    result = {
        "benchmark": "horizonstream.bench", "preset": args.preset, "size_wxh": [W, H], "device": str(device),
        "backend": model.backend, "window": args.window, "chunk": args.chunk,
        "parameters": sum(t.numel() for t in model.parameters()), "machine": machine,
        "cpu_runs_in_fresh_processes": isolate,
        "cpu_malloc_mmap_threshold": "65536" if isolate else None, "runs": [],
    }
    print(f"# {args.preset} on {device} ({machine.get('gpu', machine['processor'] or 'cpu')}, "
          f"{machine['cpu_threads']} threads), {W}x{H}, window {args.window}, chunk {args.chunk}, "
          f"backend {model.backend}", flush=True)
    print(f"{'dtype':>5} {'frames':>6} {'fps':>8} {'ms/frame':>9} {'steady':>8} {'median':>8} {'first10%':>9} "
          f"{'last10%':>8} {'peak MiB':>9} {'state MiB':>9}", flush=True)
    for name in dtypes:
        dt = DTYPES[name]
        # warm-up: kernel loading, allocator growth, cuDNN / oneDNN choices
        if not isolate:
            run_stream(model, device, args.window + 2 * args.chunk, args.size, dt, args.window, args.chunk, pool)
        rows = []
        fmt = lambda v: f"{v:.2f}" if v is not None else "-"

        def record(r) -> None:
            r["dtype"] = name
            rows.append(r)
            result["runs"].append(r)
            write(result)  # after every run: a GPU call cut by its time limit keeps what finished
            print(f"{name:>5} {r['frames']:>6} {r['fps']:>8.2f} {r['ms_per_frame']:>9.2f} "
                  f"{fmt(r['ms_per_frame_steady']):>8} {fmt(r['ms_per_frame_steady_median_block']):>8} "
                  f"{fmt(r['ms_per_frame_steady_first_10pct']):>9} "
                  f"{fmt(r['ms_per_frame_steady_last_10pct']):>8} {r['peak_memory_bytes'] / 2**20:>9.1f} "
                  f"{r['state_bytes'] / 2**20:>9.2f}" + (f"  ({r['measured_as']})" if "measured_as" in r else ""),
                  flush=True)

        streams = [(max(args.frames), sorted(set(args.frames))[:-1])] if args.one_stream else \
            [(n, ()) for n in args.frames]
        for n, prefixes in streams:
            if isolate:
                import multiprocessing as mp
                # glibc's dynamic mmap threshold lets large freed blocks stay in the heap, at
                # addresses that shift from chunk to chunk, so the peak RSS would keep creeping
                # up with the number of chunks although live memory is flat; a fixed threshold
                # maps and unmaps every large block, so the RSS follows live memory (and the
                # tiny model runs ~20 % slower). The spawned worker reads it at start.
                os.environ.setdefault("MALLOC_MMAP_THRESHOLD_", "65536")
                with mp.get_context("spawn").Pool(1) as workers:
                    r = workers.apply(_isolated_run, (args, n, name, prefixes))
                for prefix in r.pop("prefixes"):
                    record(prefix)
            else:
                # in this process: each prefix row is written as soon as it is measured
                r = run_stream(model, device, n, args.size, dt, args.window, args.chunk, pool, prefixes,
                               on_prefix=record)
                r.pop("prefixes")
            record(r)
        short, longest = rows[0], rows[-1]

        def ratio(a, b):
            return a / b if a is not None and b else None

        lb = longest["ms_per_frame_steady_blocks"]
        bars = {
            "peak_memory_ratio_longest_vs_first": longest["peak_memory_bytes"] / short["peak_memory_bytes"],
            "steady_ms_per_frame_ratio_longest_vs_first":
                ratio(longest["ms_per_frame_steady"], short["ms_per_frame_steady"]),
            "median_block_ms_per_frame_ratio_longest_vs_first":
                ratio(longest["ms_per_frame_steady_median_block"], short["ms_per_frame_steady_median_block"]),
            "longest_last3_vs_first3_blocks": ratio(_median(lb[-3:]), _median(lb[:3])) if len(lb) >= 6 else None,
        }
        bars["memory_bar_met (<= 1.05)"] = bars["peak_memory_ratio_longest_vs_first"] <= 1.05
        robust = [bars["median_block_ms_per_frame_ratio_longest_vs_first"], bars["longest_last3_vs_first3_blocks"]]
        bars["time_bar_met (median blocks within 10%)"] = all(v is not None and abs(v - 1) <= 0.10 for v in robust)
        result.setdefault("bars", {})[name] = bars
        fmt3 = lambda v: f"{v:.3f}" if v is not None else "-"
        print(f"# {name}: peak memory {short['frames']}→{longest['frames']} frames ×"
              f"{fmt3(bars['peak_memory_ratio_longest_vs_first'])}; steady ms/frame ×"
              f"{fmt3(bars['steady_ms_per_frame_ratio_longest_vs_first'])} (median block ×"
              f"{fmt3(bars['median_block_ms_per_frame_ratio_longest_vs_first'])}); longest run, last/first "
              f"3 blocks ×{fmt3(bars['longest_last3_vs_first3_blocks'])}", flush=True)
    write(result)
    if args.json:
        print(f"# wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
