"""Smoke run of the MPC benchmark: a few steps, the JSON keys and positive numbers (no timing aims),
and that each row's step times come from a controller set up as the bench reports."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

import fmu_controller.mpc
from cosim.tools.bench import OTHER_KEYS, run_bench
from cosim.tools.bench_system import training_time


def _record_controller_configs(monkeypatch) -> list:
    """Every MpcConfig a controller is built with in this process, in order."""
    used = []

    class RecordingController(fmu_controller.mpc.MpcController):
        def __init__(self, config, *args, **kwargs):
            used.append(config)
            super().__init__(config, *args, **kwargs)

    monkeypatch.setattr(fmu_controller.mpc, "MpcController", RecordingController)
    return used


def test_tiny_bench_writes_the_keys_with_positive_numbers(tmp_path, project_fmus, monkeypatch):
    used = _record_controller_configs(monkeypatch)
    lines: list[str] = []
    out = tmp_path / "bench" / "mpc.json"
    result = run_bench(out, steps=6, nlp_steps=4, warmup_steps=2, backends=("qpoases", "daqp"),
                       measure_rss=False, fmu_dir=project_fmus, closed_loop_s=0.3, echo=lines.append)
    data = json.loads(out.read_text())
    for key in ("default_backend", "mpc_step_us", "nlp_reference_step_us", "speedup_vs_nlp", "machine") + OTHER_KEYS:
        assert key in data, key
    assert data["default_backend"] == "daqp"
    assert set(data["mpc_step_us"]) == {"qpoases", "daqp"}
    for row in data["mpc_step_us"].values():
        assert set(row) == {"median", "p90", "p99", "max"}
        assert 0 < row["median"] <= row["p90"] <= row["p99"] <= row["max"]
    assert 0 < data["nlp_reference_step_us"]["median"] <= data["nlp_reference_step_us"]["p99"]
    assert data["speedup_vs_nlp"] > 0 and data["machine"]["cores"] >= 1 and data["machine"]["cpu_model"]
    loop = data["fmu_closed_loop"]
    assert loop["steps"] == 30 and loop["simulated_s"] == pytest.approx(0.3)
    assert data["closed_loop_wall_s"] == loop["wall_s"] > 0 and data["real_time_factor"] == loop["real_time_factor"] > 0
    assert loop["wall_with_setup_s"] > loop["wall_s"]
    # the parts add up to the stepping wall time, each positive
    assert loop["controller_solve_s"] > 0 and loop["plant_core_s"] > 0 and data["fmu_overhead_us_per_step"] > 0
    assert (loop["controller_solve_s"] + loop["plant_core_s"] + 1e-6 * loop["steps"] * data["fmu_overhead_us_per_step"]
            == pytest.approx(loop["wall_s"]))
    assert loop["violations"]["theta"] == 0 and data["train_wall_s"] is None  # training not asked for
    assert data["aims"]["closed_loop_wall_s"]["value"] == loop["wall_s"]
    assert data["aims"]["controller_peak_rss_mb"]["met"] is None  # not measured here
    assert result["mpc_step_us"] == data["mpc_step_us"]
    assert any("speedup" in line for line in lines) and any("model" in line for line in lines)
    assert any(line.startswith("closed loop through the FMUs") for line in lines)
    assert "aim controller_peak_rss_mb: not measured in this run" in lines

    # The in-process rows (then the NLP reference) were timed on controllers set up as reported:
    # the row's backend, the reported settings, and a loop that ran every step and moved along the path.
    rows = [*data["mpc_step_us"], "nlp"]
    assert len(used) == len(rows)
    for row, config in zip(rows, used):
        fields = dataclasses.asdict(config)
        reported = {k: v for k, v in data["settings"].items() if k in fields}
        assert len(reported) >= 4, data["settings"]  # the bounds and the path period
        for key, value in reported.items():  # a scalar setting is every motor's (or torque's) bound
            assert np.all(np.asarray(fields[key]) == value), (row, key, fields[key], value)
        assert config.solver_mode == ("nlp" if row == "nlp" else "rti"), row
        if row != "nlp":
            assert config.backend == row
        loop = data["loops"][row]
        assert sum(loop["statuses"].values()) == (4 if row == "nlp" else 6) and loop["xi"] > 0, row


def test_bench_rejects_step_counts_with_nothing_to_measure(tmp_path):
    with pytest.raises(ValueError, match="expected > warmup_steps"):
        run_bench(tmp_path / "x.json", steps=3, warmup_steps=3, measure_rss=False, echo=lambda _: None)
    with pytest.raises(ValueError, match="backends: expected names"):
        run_bench(tmp_path / "x.json", steps=5, nlp_steps=5, warmup_steps=1, backends=("hpipm",),
                  measure_rss=False, echo=lambda _: None)


def test_training_time_says_why_it_is_not_measured_without_torch(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch now raises ImportError
    out = training_time(tmp_path / "missing.npz", plant_fmu=tmp_path / "none.fmu", echo=lambda _: None)
    assert out["train_wall_s"] is None and out["collect_wall_s"] is None
    assert "torch is not installed" in out["reason"]


def test_bench_controller_is_the_fmu_default_configuration_with_test2_parameters():
    import tomllib

    from cosim.tools.bench import bench_config
    from cosim.core.paths import REPO_ROOT
    from fmu_controller import controller_spec

    system = tomllib.loads((REPO_ROOT / "systems" / "test2.toml").read_text())
    test2 = system["components"]["controller"]["parameters"]
    fmu_config = controller_spec.config_from_parameters({**controller_spec.default_parameters(), **test2})
    assert bench_config() == fmu_config
    assert bench_config().velocity_anchor == controller_spec.default_parameters()["velocity_anchor"] == "plan"
