"""The latency benchmark runs end to end, writes spreads and verdicts, and can measure
another commit's code beside this one."""

from __future__ import annotations

import json

import pytest

from tacvla.model.bench import LatencyArgs, latency, main, ratio, spread, verdict
from tacvla.model.bench_worker import TRAIN_STEP


def test_latency_smoke_writes_spreads_and_ratios(tmp_path, capsys):
    out = tmp_path / "latency.json"
    latency(LatencyArgs(repeats=2, warmup=0, num_steps=1, kv=False, threads=1, json=out))
    results = json.loads(out.read_text())
    assert set(results["wall_ms"]["current"]) == {
        "no-tactile", "gate-open", "gate-closed-skip", "gate-closed-masked",
        "gate-open-compiled", TRAIN_STEP,
    }  # fmt: skip
    for kind in ("wall_ms", "cpu_ms"):
        row = results[kind]["current"]["gate-open"]
        assert 0 < row["min"] <= row["median"] <= row["p90"]
    ratios = results["ratios"]["current"]
    for key in (
        "tactile_overhead",
        "gate_closed_skip_ratio",
        "gate_closed_masked_ratio",
        "compiled_speedup",
    ):
        assert ratios[key]["value"] > 0
    assert ratios["tactile_overhead"]["verdict"] in ("met", "missed", "unclear")
    assert set(results["chunk_target"]["current"]) >= {"gate-open", "no-tactile"}
    assert "provenance" in results and results["machine"]["cpu_count"] >= 1
    assert "gate_closed_skip_ratio" in capsys.readouterr().out


def test_latency_at_pi05_proportions_times_the_prefix_the_cached_steps_follow(tmp_path):
    out = tmp_path / "latency.json"
    latency(LatencyArgs(repeats=1, warmup=0, num_steps=2, train=False, threads=1, json=out))
    results = json.loads(out.read_text())
    wall = results["wall_ms"]["current"]
    assert {"kv-cached", "kv-recompute", "kv-cached-no-tactile", "kv-prefix"} <= set(wall)
    ratios = results["ratios"]["current"]
    for key in ("kv_cache_speedup", "kv_cache_bound", "tactile_overhead_pi05_proportions"):
        assert ratios[key]["value"] > 0
    assert ratios["kv_cache_bound"]["target"] is None  # a diagnostic, not a goal


def test_spread_and_ratio_verdicts():
    assert spread([3.0, 1.0, 2.0]) == {
        "min": 1.0,
        "p10": 1.2,
        "median": 2.0,
        "p90": 2.8,
        "max": 3.0,
    }
    # per-round ratios 1.0, 1.1, 1.2: p10 1.02, p90 1.18
    entry = ratio([10.0, 11.0, 12.0], [10.0, 10.0, 10.0], "<=", 1.05)
    assert entry["value"] == pytest.approx(1.1) and entry["verdict"] == "unclear"
    assert verdict(1.02, 1.18, "<=", 1.2) == "met"
    assert verdict(1.02, 1.18, "<=", 1.0) == "missed"
    assert verdict(4.0, 6.0, ">=", 5.0) == "unclear"
    assert verdict(5.1, 6.0, ">=", 5.0) == "met"
    assert verdict(4.0, 4.9, ">=", 5.0) == "missed"
    assert verdict(0.0, 9.0, "<=", None) is None


@pytest.mark.slow
def test_baseline_runs_in_workers_and_matches_its_own_actions(tmp_path):
    out = tmp_path / "latency.json"
    args = LatencyArgs(
        repeats=1, warmup=0, num_steps=1, kv=False, threads=1, baseline="HEAD", json=out
    )
    latency(args)
    results = json.loads(out.read_text())
    assert set(results["wall_ms"]) == {"current", "baseline"}
    packages = {v: results["versions"][v]["package"] for v in ("baseline", "current")}
    assert packages["current"] == "src/tacvla/__init__.py"  # no path of this machine
    assert packages["baseline"].startswith("git archive ") and "/tmp" not in packages["baseline"]
    assert set(results["speedup_vs_baseline"]) == set(results["wall_ms"]["current"])
    differences = results["max_action_difference_vs_baseline"]
    assert "gated-contact-cached" in differences
    assert max(differences.values()) < 1e-4  # uncommitted edits aside, HEAD is this code


def test_cli_parses_the_latency_subcommand(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["latency", "--help"])
    assert exit_.value.code == 0
    assert "--baseline" in capsys.readouterr().out
