"""The per-kernel profiler CLI (horizonstream_kernels.profile) on the CPU."""
import json

import torch

from horizonstream_kernels import profile


def test_profile_call_attributes_time_to_ops():
    x = torch.randn(256, 256)
    table = profile.profile_call(lambda: (x @ x).sum(), torch.device("cpu"), reps=2)
    assert "aten::matmul" in table or "aten::mm" in table
    assert all(v["us"] >= 0 and v["count"] >= 1 for v in table.values())


def test_cli_writes_a_table_per_pass(tmp_path, capsys):
    out = tmp_path / "profile.json"
    assert profile.main(["--device", "cpu", "--only", "local_attention", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [c["pass"] for c in data["cases"]] == ["fwd", "fwd+bwd"]
    fwd = data["cases"][0]
    assert fwd["total_ms"] > 0 and fwd["kernels"][0]["name"] == "horizonstream::local_attention_fwd"
    assert "local_attention fwd (8, 256, 3, 4, 64)" in capsys.readouterr().out
