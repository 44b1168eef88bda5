"""Smoke run of the MPC benchmark: a few steps, the JSON keys and positive numbers (no timing aims)."""

from __future__ import annotations

import json

import pytest

from cosim.bench import OTHER_KEYS, run_bench


def test_tiny_bench_writes_the_keys_with_positive_numbers(tmp_path):
    lines: list[str] = []
    out = tmp_path / "bench" / "mpc.json"
    result = run_bench(out, steps=6, nlp_steps=4, warmup_steps=2, backends=("qpoases", "daqp"),
                       measure_rss=False, echo=lines.append)
    data = json.loads(out.read_text())
    for key in ("default_backend", "mpc_step_us", "nlp_reference_step_us", "speedup_vs_nlp", "machine") + OTHER_KEYS:
        assert key in data, key
    assert data["default_backend"] == "daqp"
    assert set(data["mpc_step_us"]) == {"qpoases", "daqp", "active-set+qpoases"}
    for row in data["mpc_step_us"].values():
        assert set(row) == {"median", "p90", "p99", "max"}
        assert 0 < row["median"] <= row["p90"] <= row["p99"] <= row["max"]
    assert 0 < data["nlp_reference_step_us"]["median"] <= data["nlp_reference_step_us"]["p99"]
    assert data["speedup_vs_nlp"] > 0 and data["machine"]["cores"] >= 1 and data["machine"]["cpu_model"]
    assert data["closed_loop_wall_s"] > 0 and data["real_time_factor"] > 0
    assert result["mpc_step_us"] == data["mpc_step_us"]
    assert any("speedup" in line for line in lines) and any("model" in line for line in lines)


def test_bench_rejects_step_counts_with_nothing_to_measure(tmp_path):
    with pytest.raises(ValueError, match="expected > warmup_steps"):
        run_bench(tmp_path / "x.json", steps=3, warmup_steps=3, measure_rss=False, echo=lambda _: None)
    with pytest.raises(ValueError, match="backends: expected names"):
        run_bench(tmp_path / "x.json", steps=5, nlp_steps=5, warmup_steps=1, backends=("hpipm",),
                  measure_rss=False, echo=lambda _: None)
