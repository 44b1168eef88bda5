"""The acquisition protocol: 55 points × 32 combinations, 5° at the joint, bounds, sample counts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.core.errors import ConfigError
from cosim.paper.excitation import (PAPER_SAMPLES, ExcitationConfig, build_excitation, plot_excitation,
                              write_schedule_csv)
from cosim.core.schedule import read_schedule_csv
from plant_models import kinematics as K
from plant_models import params as P
from plant_models import plant_spec

BOUNDS = np.asarray(P.THETA_MAX_RAD)
AMPLITUDE_DEG = 5.0


@pytest.fixture(scope="module")
def full():
    return build_excitation()


def test_every_point_and_combination_is_excited_once(full) -> None:
    cfg = full.config
    assert cfg.n_points == 55 and len(cfg.combinations) == 32
    sel = full.point >= 0
    pairs, counts = np.unique(np.stack([full.point[sel], full.combination[sel]]), axis=1, return_counts=True)
    assert pairs.shape[1] == 55 * 32
    assert np.all(counts == cfg.period_steps)
    # windows are contiguous: a (point, combination) pair never comes back later
    change = np.flatnonzero(np.diff(full.point * 100 + full.combination) != 0)
    assert len(change) + 1 == 55 * 32 + 55  # 1760 windows plus 55 moves (the approach and 54 between points)


def test_joint_amplitude_is_five_degrees_and_still_joints_stay_still(full) -> None:
    for point in (0, 17, 54):
        q0 = K.joint_angles_np(full.postures_rad[point])[[0, 1, 3, 5, 6]]
        for combo in range(32):
            sel = (full.point == point) & (full.combination == combo)
            dev = full.q_cmd[sel] - q0
            for j in range(5):
                peak = np.degrees(np.abs(dev[:, j]).max())
                if (combo >> j) & 1:
                    # the sampled peak lies within one step of the true 5° peak
                    assert AMPLITUDE_DEG * 0.999 < peak <= AMPLITUDE_DEG + 1e-9, (point, combo, j, peak)
                    # a sinusoid: both signs, symmetric
                    assert np.degrees(dev[:, j].min()) == pytest.approx(-np.degrees(dev[:, j].max()), abs=1e-6)
                else:
                    assert peak < 1e-9, (point, combo, j, peak)


def test_motor_commands_follow_the_nominal_joint_map(full) -> None:
    # q_cmd is the joint-space sinusoid; theta_cmd must be its image under the nominal map.
    q = K.joint_angles_np(full.theta_cmd[::97])[:, [0, 1, 3, 5, 6]]
    np.testing.assert_allclose(q, full.q_cmd[::97], atol=1e-9)


def test_commands_stay_within_bounds_and_velocities_moderate(full) -> None:
    assert np.all(np.abs(full.theta_cmd) < BOUNDS)
    assert np.abs(full.theta_dot_cmd).max() <= 20.0
    # the velocity command is the derivative of the position command (trapezoid rule per step)
    dt = full.config.step_s
    avg = 0.5 * (full.theta_dot_cmd[1:] + full.theta_dot_cmd[:-1])
    assert np.abs(np.diff(full.theta_cmd, axis=0) / dt - avg).max() < 0.05
    # smooth: no velocity step anywhere (|Δv| per 10 ms within what 110 rad/s² gives)
    assert np.abs(np.diff(full.theta_dot_cmd, axis=0)).max() < 110.0 * dt
    assert np.allclose(full.theta_cmd[0], 0.0) and np.allclose(full.theta_dot_cmd[0], 0.0)


def test_points_lie_on_the_circle_and_the_postures_reach_them(full) -> None:
    t = full.targets_m
    assert t.shape == (55, 3)
    np.testing.assert_allclose(np.hypot(t[:, 0], t[:, 1]), P.PATH_RADIUS_M, atol=1e-12)
    np.testing.assert_allclose(t[:, 2], P.PATH_Z_M, atol=1e-12)
    angles = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    np.testing.assert_allclose(np.diff(angles), 2 * math.pi / 55, atol=1e-9)
    np.testing.assert_allclose(K.tip_position_np(full.postures_rad), t, atol=1e-8)
    # continuation: neighbouring postures are close (no jump to another IK branch)
    assert np.abs(np.diff(full.postures_rad, axis=0)).max() < 3.0


def test_sample_counts_are_as_documented(full) -> None:
    cfg = full.config
    assert cfg.total_steps == 800 + 55 * 32 * 250 + 54 * 100 == 446200
    assert full.time_s.shape == (446200,)
    np.testing.assert_allclose(full.time_s[:3], [0.0, 0.01, 0.02])
    keep = full.subsample_indices(seed=0)
    assert keep.shape == (PAPER_SAMPLES,) == (17442,)
    assert np.all(np.diff(keep) > 0) and keep[-1] < 446200
    assert np.array_equal(keep, full.subsample_indices(seed=0))
    assert not np.array_equal(keep, full.subsample_indices(seed=1))
    # every combination contributes samples (~10 per combination per point on average)
    per_combo = np.bincount(full.combination[keep][full.combination[keep] >= 0], minlength=32)
    assert per_combo.min() > 400


def test_schedule_csv_round_trips_through_the_masters_reader(tmp_path, saved_figures) -> None:
    exc = build_excitation(ExcitationConfig(n_points=2, combinations=(0, 5, 31), approach_s=1.0))
    path = write_schedule_csv(exc, tmp_path / "schedule.csv")
    table = read_schedule_csv(path, "linear")
    # the commanded motion only: cmd_valid keeps its start (true), the streamed plan and cmd_step are for
    # a robot on its own clock and stay at their starts
    assert set(table.signals) == set(plant_spec.THETA_CMD_NAMES + plant_spec.THETA_DOT_CMD_NAMES)
    assert table.units["theta_cmd_W"] == "rad" and table.units["theta_dot_cmd_j1"] == "rad/s"
    np.testing.assert_allclose(table.time_s, exc.time_s, atol=1e-12)
    np.testing.assert_allclose(table.values["theta_cmd_R"], exc.theta_cmd[:, 0], rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(table.values["theta_dot_cmd_e2"], exc.theta_dot_cmd[:, 2], rtol=1e-11, atol=1e-11)
    png = plot_excitation(exc, tmp_path / "fig3.png")
    saved_figures.check(png, axes=5)  # one panel per motor


@pytest.mark.parametrize("field,value", [("frequency_hz", 0.3), ("n_points", 0), ("combinations", (0, 32)),
                                         ("combinations", (1, 1)), ("amplitude_rad", -0.1), ("move_s", 0.015),
                                         ("step_s", 0.02)])
def test_config_rejects_bad_values_naming_the_field(field: str, value) -> None:
    with pytest.raises(ConfigError, match=field):
        ExcitationConfig(**{field: value})


def test_collect_runs_the_protocol_through_the_master_on_the_plant_fmu(tmp_path) -> None:
    import json

    from cosim.paper.collect import collect
    from cosim.packaging.fmu_build import REGISTRY, build_fmu

    spec = next(s for s in REGISTRY if s.name == "MicroIgesPlant")
    outcome = build_fmu(spec, tmp_path / "fmus")
    assert outcome.path is not None and not outcome.problems
    cfg = ExcitationConfig(n_points=2, combinations=(0, 8, 31), approach_s=4.0, n_samples=250)
    res = collect(tmp_path / "data.npz", plant_fmu=outcome.path, config=cfg, seed=5)
    assert res.n_samples == 250 and res.n_steps == cfg.total_steps - 1
    exc = build_excitation(cfg)
    with np.load(res.data_path) as d:
        assert d["theta"].shape == (250, 5) and d["theta_dot"].shape == (250, 5) and d["tau_mnm"].shape == (250, 6)
        np.testing.assert_array_equal(d["step"], exc.subsample_indices(5))
        # the row at step k holds the command of t_k and the plant's measurement at t_k
        np.testing.assert_allclose(d["theta_cmd"], exc.theta_cmd[d["step"]], atol=1e-9)
        # the servo follows the command closely (within 0.1 rad), torques within the motor limit
        assert np.abs(d["theta"] - d["theta_cmd"]).max() < 0.1
        assert np.abs(d["tau_mnm"]).max() <= P.TAU_MOTOR_MAX_MNM
        meta = json.loads(str(d["metadata_json"]))
    assert meta["seed"] == 5 and meta["plant_fmu_parameters"]["noise_seed"] == 5
    assert meta["plant_parameters"]["tau_noise_std_mnm"] == [0.028, 0.065, 0.037, 0.041, 0.048, 0.039]
    assert meta["excitation"]["n_points"] == 2 and "code_version" in meta
