"""Packaging facts: imports, the build, the benchmark CLI."""
import json
import os
import shutil
import subprocess
import sys

import pytest
import torch

import horizonstream_kernels  # noqa: F401  (importing it registers the ops)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_import_needs_no_gpu_triton_or_fla():
    code = (
        "import sys, horizonstream_kernels, horizonstream;"
        "bad = [m for m in ('triton', 'fla') if m in sys.modules];"
        "assert not bad, bad;"
        "assert horizonstream_kernels.extension_loaded()"
    )
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)


def test_every_op_is_registered_for_cpu():
    for name in ("chunk_gla_fwd", "fused_recurrent_gla_fwd", "chunk_gla_bwd", "gla_step_",
                 "local_attention_fwd", "local_attention_bwd", "rope3d",
                 "gated_delta_fwd", "gated_delta_bwd"):
        op = getattr(torch.ops.horizonstream, name)
        assert torch._C._dispatch_has_kernel_for_dispatch_key(op._qualified_op_name, "CPU"), name


def test_benchmark_cli_writes_json(tmp_path, monkeypatch):
    from horizonstream_kernels import bench

    small = [(1, 80, 2, 16, 16)]
    monkeypatch.setattr(bench, "CPU_SHAPES", small)
    monkeypatch.setattr(bench, "CPU_STEP_SHAPES", [(2, 1, 2, 16, 16)])
    out = tmp_path / "r.json"
    assert bench.main(["--device", "cpu", "--json", str(out), "--quiet"]) == 0
    report = json.loads(out.read_text())
    impls = {(r["op"], r["impl"], r["pass_"]) for r in report["rows"]}
    assert ("chunk_gla", "horizonstream", "fwd") in impls
    assert ("chunk_gla", "horizonstream", "fwd+bwd") in impls
    assert ("chunk_gla", "naive recurrence", "fwd") in impls
    assert ("gla_step", "horizonstream", "step") in impls
    assert all(r["ms"] > 0 and r["floor_fraction"] > 0 for r in report["rows"])
    assert report["copy_bandwidth_gbs"] > 0
    assert any("vs naive recurrence" in k for k in report["speedups"])


@pytest.mark.slow
def test_cmake_build_and_cpp_smoke_test(tmp_path):
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed")
    prefix = torch.utils.cmake_prefix_path
    build = tmp_path / "build"
    subprocess.run(["cmake", "-S", ROOT, "-B", str(build), f"-DCMAKE_PREFIX_PATH={prefix}"],
                   check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(build), "-j2"], check=True, capture_output=True)
    result = subprocess.run([str(build / "hs_smoke_test")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "OK" in result.stdout
