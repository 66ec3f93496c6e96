"""The latency benchmark runs end to end and writes the ratios the README quotes."""

from __future__ import annotations

import json

import pytest

from tacvla.model.bench import LatencyArgs, latency, main


def test_latency_smoke_writes_ratios(tmp_path, capsys):
    out = tmp_path / "latency.json"
    latency(LatencyArgs(repeats=1, warmup=0, num_steps=1, kv=False, json=out))
    results = json.loads(out.read_text())
    for key in ("tactile_overhead", "gate_closed_skip_ratio", "gate_closed_masked_ratio"):
        assert results[key] > 0
    assert set(results["median_ms"]) == {
        "no-tactile", "gate-open", "gate-closed-skip", "gate-closed-masked",
    }  # fmt: skip
    assert "gate_closed_skip_ratio" in capsys.readouterr().out


def test_cli_parses_the_latency_subcommand(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["latency", "--help"])
    assert exit_.value.code == 0
    assert "--config" in capsys.readouterr().out
