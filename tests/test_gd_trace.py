"""horizonstream_kernels.gd_trace's reader and summary on a synthetic HORIZONSTREAM_GD_TRACE
file (the CUDA side, which writes real ones, is tested in test_gated_delta_cuda.py)."""

import pytest
import torch

from horizonstream_kernels import gd_trace


def _write(path, prep, walk, overlapped, khz, magic=gd_trace.MAGIC, extra=0, tiled=None, solve=None):
    """prep as read_trace returns it (phase cycles); the file holds the cycle counter at the
    phases' bounds (from an arbitrary origin), and the tiled-solve bit (or the solve's form,
    `solve`: gd_trace.SOLVE_FORMS' index) above the SM."""
    header = torch.tensor([magic, prep.shape[0], walk.shape[0], int(overlapped), khz], dtype=torch.int64)
    counter = torch.cat([torch.full((prep.shape[0], 1), 12345, dtype=torch.int64), prep[:, 3:]], dim=1).cumsum(1)
    raw = torch.cat([prep[:, :3], counter], dim=1)
    if tiled is not None:
        raw[:, 0] |= tiled.long() << 32
    if solve is not None:
        raw[:, 0] |= solve.long() << 32
    data = torch.cat([header, raw.reshape(-1), walk.reshape(-1), torch.zeros(extra, dtype=torch.int64)])
    path.write_bytes(data.numpy().tobytes())


def test_read_and_summarize(tmp_path):
    # SM 0 holds the walk block; SM 1 does not. Times in ns; 1 GHz, so a cycle is a ns.
    prep = torch.tensor([
        # sm, start, end, five phases (cycles)
        [0, 1000, 5000, 1000, 1000, 1000, 500, 500],
        [0, 5000, 9000, 1000, 1000, 1000, 500, 500],
        [1, 1000, 3000, 500, 500, 500, 250, 250],
        [1, 1000, 3000, 500, 500, 500, 250, 250],
        [1, 3000, 5000, 500, 500, 500, 250, 250],
    ], dtype=torch.int64)
    walk = torch.tensor([[0, 500, 10000, 3000]], dtype=torch.int64)
    path = tmp_path / "t.bin"
    tiled = torch.tensor([True, False, True, True, False])
    _write(path, prep, walk, True, 1_000_000, tiled=tiled)
    t = gd_trace.read_trace(path)
    assert t.overlapped and t.clock_khz == 1_000_000
    assert torch.equal(t.prep, prep) and torch.equal(t.walk, walk) and torch.equal(t.prep_tiled, tiled)
    s = gd_trace.summarize(t)
    assert s["prep_span_us"] == pytest.approx(8.0) and s["walk_span_us"] == pytest.approx(9.5)
    assert s["walk_start_us"] == 0 and s["prep_start_us"] == pytest.approx(0.5)
    assert s["walk_end_after_prep_us"] == pytest.approx(1.0) and s["walk_poll_us"] == pytest.approx(3.0)
    beside, elsewhere = s["groups"]["beside a walk block"], s["groups"]["elsewhere"]
    assert (beside["sms"], beside["blocks"], elsewhere["sms"], elsewhere["blocks"]) == (1, 2, 1, 3)
    assert beside["block_us"] == pytest.approx(4.0) and elsewhere["block_us"] == pytest.approx(2.0)
    assert beside["resident_per_sm"] == pytest.approx(1.0) and elsewhere["resident_per_sm"] == pytest.approx(0.75)
    assert beside["phases_us"]["solve"] == pytest.approx(1.0) and elsewhere["phases_us"]["flag"] == pytest.approx(0.25)
    # not overlapped: every transform block is "elsewhere"
    _write(path, prep, walk, False, 1_000_000)
    assert list(gd_trace.summarize(gd_trace.read_trace(path))["groups"]) == ["elsewhere"]


def test_bad_files(tmp_path):
    prep = torch.zeros(2, 8, dtype=torch.int64)
    walk = torch.zeros(1, 4, dtype=torch.int64)
    path = tmp_path / "t.bin"
    _write(path, prep, walk, True, 1, magic=7)
    with pytest.raises(ValueError, match="not a HORIZONSTREAM_GD_TRACE file"):
        gd_trace.read_trace(path)
    _write(path, prep, walk, True, 1, extra=3)
    with pytest.raises(ValueError, match="30 values, the header announces 27 or 87"):
        gd_trace.read_trace(path)
    path.write_bytes(b"\0" * 44)
    with pytest.raises(ValueError, match="44 bytes"):
        gd_trace.read_trace(path)
    _write(path, torch.zeros(0, 8, dtype=torch.int64), walk, True, 1)
    with pytest.raises(ValueError, match="no transform blocks"):
        gd_trace.summarize(gd_trace.read_trace(path))


def test_walk_step_samples(tmp_path):
    # one sequence of 2 heads, 40 chunks; transform block (c, h) ends at 1000 (c + 1) + 10 h ns;
    # walk block b (head b % 2) reaches chunk c's step 500 + 100 c ns after that
    heads, chunks = 2, 40
    end = torch.tensor([[1000 * (c + 1) + 10 * h for h in range(heads)] for c in range(chunks)])
    prep = torch.zeros(chunks * heads, 8, dtype=torch.int64)
    prep[:, 1] = end.reshape(-1) - 900
    prep[:, 2] = end.reshape(-1)
    prep[:, 3:] = 100
    walk = torch.zeros(heads, 4 + gd_trace.WALK_STEP_SAMPLES, dtype=torch.int64)
    walk[:, 0] = torch.tensor([5, 6])
    walk[:, 1] = 50
    walk[:, 2] = 60000
    for b in range(heads):
        for i, c in enumerate((0, 16, 32)):
            walk[b, 4 + i] = end[c, b] + 500 + 100 * c
    path = tmp_path / "steps.bin"
    _write(path, prep, walk, True, 1_000_000)
    t = gd_trace.read_trace(path)
    assert torch.equal(t.walk, walk[:, :4]) and torch.equal(t.walk_steps, walk[:, 4:])
    s = gd_trace.summarize(t, heads=heads)
    assert list(s["walk_lag_us"]) == [0, 16, 32]
    assert [s["walk_lag_us"][c] for c in (0, 16, 32)] == pytest.approx([0.5, 2.1, 3.7])
    assert s["walk_chunk_us"] == pytest.approx([1.1, 1.1]) and s["prep_chunk_us"] == pytest.approx([1.0, 1.0])
    assert "walk_lag_us" not in gd_trace.summarize(t)  # (without heads: no per-head mapping)
    with pytest.raises(ValueError, match="not one sequence of 3 heads"):
        gd_trace.summarize(t, heads=3)
    # a file without the step samples (4 values a walk block) reads as before, without the lag
    _write(path, prep, walk[:, :4], True, 1_000_000)
    t = gd_trace.read_trace(path)
    assert t.walk_steps.shape == (heads, 0) and "walk_lag_us" not in gd_trace.summarize(t, heads=heads)


def test_env_option():
    # NAME=VALUE for the traced calls; anything else is refused before CUDA is looked for
    assert gd_trace._env_setting("HORIZONSTREAM_GD_WALK_COLUMNS=32") == ("HORIZONSTREAM_GD_WALK_COLUMNS", "32")
    assert gd_trace._env_setting("A=b=c") == ("A", "b=c") and gd_trace._env_setting("A=") == ("A", "")
    for bad in ("NOEQUALS", "=32", "HORIZONSTREAM_GD_OVERLAP=off"):
        with pytest.raises(SystemExit):
            gd_trace.main(["--env", bad])


def test_solve_forms(tmp_path):
    """Bits 32-33 of the SM word: the transform's form of the solve (rows, tiled, mma), the SM below."""
    prep = torch.tensor([[3, 1000, 2000, 1, 1, 1, 1, 1]] * 3, dtype=torch.int64)
    walk = torch.tensor([[0, 500, 3000, 10]], dtype=torch.int64)
    path = tmp_path / "t.bin"
    _write(path, prep, walk, False, 1_000_000, solve=torch.tensor([0, 1, 2]))
    t = gd_trace.read_trace(path)
    assert t.prep_solve.tolist() == [0, 1, 2] and t.prep_tiled.tolist() == [False, True, False]
    assert t.prep[:, 0].tolist() == [3, 3, 3]
    assert [gd_trace.SOLVE_FORMS[i] for i in t.prep_solve.tolist()] == ["rows", "tiled", "mma"]
