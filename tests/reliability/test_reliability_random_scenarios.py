"""Randomized closed loops (seeded): random bounds, weights, paths and plant perturbations.

CONTROLLERS random controller set-ups, each with PLANTS_PER_CONTROLLER random plants, run
STEPS steps in-process (MpcController + TendonPlant, as the FMUs would run them; and the native
controller on the same draws, tests/native/controller_harness.py). Drawn:

- bounds: |theta_dot| <= 2..100 rad/s, |theta_ddot| <= 2..100 rad/s², |tau| <= 0.3..2 mN·m,
  position bounds 50-100 % of the paper's (each side of each motor drawn alone), always
  containing the start posture;
- weights: each entry of each paper weight (w_p, w_s, w_t, w_a, w_sigma) times 10^U(-1, 1);
- path: radius 5-15 mm, z 0.049-0.053 m, T 10-40 s, s_ref 0.5-1, reachable (the controller's
  inverse-kinematics posture table covers the whole path, else the draw is repeated); the plant
  starts at rest at the inverse-kinematics posture of P_d(0);
- plant: friction, backlash and stiffness scale 0.5-1.5, a noise seed.

Every command must be inside the hard bounds and viable (fmu_controller.safety). The shield
guarantees that much whatever the solver does, so the test also asks that the solver did the
work: a stated share of the steps solved (status not a fallback) and the path progressed (xi
advanced) in the loops, a path that does not start being a property of the controller's weights,
never of the plant. The worst tracking error |tip − P_d(xi)| over all cases is written to
``random_scenarios.json`` under pytest's tmp dir and printed (``pytest -s``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

import fmu_controller
from fmu_controller import safety
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.torque_model import TorqueModel
from plant_models import kinematics as K
from plant_models.params import THETA_MAX_RAD
from plant_models.plant_params import PlantParams
from plant_models.transmission import TendonPlant

pytestmark = pytest.mark.reliability

SEED = 20261
CONTROLLERS = 50
PLANTS_PER_CONTROLLER = 4
STEPS = 40
START_MARGIN_RAD = 0.5  # the start posture lies at least this far inside the drawn position bounds
#: Rounding of the shield's clip arithmetic (safety.shield: < 1e-12 relative).
ROUNDING = 1e-9 * max(THETA_MAX_RAD)
#: A loop whose tip strays this far from P_d(xi) within STEPS steps is broken, whatever the draw:
#: it starts on the path, and xi only moves as fast as the plan lets it.
ERROR_LIMIT_M = 5e-3
PAPER = MpcConfig()
#: Statuses of a step whose command came from the solver's answer (see MpcStatus).
SOLVED = (MpcStatus.OK, MpcStatus.STATE_PROJECTED, MpcStatus.BOUND_REPAIRED)
#: Least share of all steps solved. Measured (2026-12, SEED 20261): 8000 of 8000 steps OK (1.0).
MIN_SOLVED_SHARE = 0.95
#: Least share of one loop's steps solved. Measured: 1.0 in every loop.
MIN_SOLVED_SHARE_PER_LOOP = 0.75
#: A loop's path has started when xi ends above this, in the middle (log scale) of the measured
#: gap: the 176 loops that started end at xi >= 1.8e-6, the other 24 (all four plants of 6
#: controllers whose weights keep s = 0) at xi < 1e-17.
XI_STARTED = 1e-11
#: Least share of loops whose path started. Measured: 176 / 200 = 0.88.
MIN_STARTED_SHARE = 0.8


def _log_uniform_factor(rng: np.random.Generator, size: int | None = None):
    return 10.0 ** rng.uniform(-1.0, 1.0, size)


def _draw_controller(rng: np.random.Generator, model) -> tuple[MpcController, np.ndarray, dict]:
    """A random controller and the start posture of its path (redrawn until the path is reachable)."""
    paper_bounds = np.asarray(THETA_MAX_RAD)
    while True:
        path = dict(path_radius_m=rng.uniform(0.005, 0.015), path_z_m=rng.uniform(0.049, 0.053),
                    path_period_s=rng.uniform(10.0, 40.0), s_ref=rng.uniform(0.5, 1.0))
        try:
            theta0 = K.inverse_kinematics(K.path_point(0.0, path["path_radius_m"], path["path_z_m"]))
        except K.InverseKinematicsError:
            continue
        # Each side of each motor: 50-100 % of the paper's bound, but containing the start posture.
        low = np.maximum(0.5, (np.abs(theta0) + START_MARGIN_RAD) / paper_bounds)
        theta_max = rng.uniform(low, 1.0) * paper_bounds
        theta_min = -rng.uniform(low, 1.0) * paper_bounds
        drawn = dict(
            theta_max_rad=tuple(theta_max), theta_min_rad=tuple(theta_min),
            theta_dot_max_rad_s=rng.uniform(2.0, 100.0), theta_ddot_max_rad_s2=rng.uniform(2.0, 100.0),
            tau_max_mnm=rng.uniform(0.3, 2.0),
            w_p=tuple(np.asarray(PAPER.w_p) * _log_uniform_factor(rng, 3)),
            w_s=PAPER.w_s * _log_uniform_factor(rng),
            w_t=tuple(np.asarray(PAPER.w_t) * _log_uniform_factor(rng, 6)),
            w_a=tuple(np.asarray(PAPER.w_a) * _log_uniform_factor(rng, 5)),
            w_sigma=tuple(np.asarray(PAPER.w_sigma) * _log_uniform_factor(rng, 6)),
            **path)
        try:  # the posture table is the inverse kinematics of the whole path: reachability
            ctl = MpcController(MpcConfig(velocity_anchor="plan", **drawn), model)
        except MpcConfigError:
            continue
        assert np.all(theta0 > ctl.bounds.theta_min) and np.all(theta0 < ctl.bounds.theta_max)
        return ctl, theta0, {k: (list(map(float, v)) if isinstance(v, tuple) else float(v)) for k, v in drawn.items()}


def _draw_plant(rng: np.random.Generator) -> dict:
    return dict(friction_scale=rng.uniform(0.5, 1.5), backlash_scale=rng.uniform(0.5, 1.5),
                stiffness_scale=rng.uniform(0.5, 1.5), noise_seed=int(rng.integers(0, 2**31)))


def _run_case(ctl: MpcController, theta0: np.ndarray, plant_params: dict) -> dict:
    cfg, b = ctl.config, ctl.bounds
    ctl.reset()
    plant = TendonPlant(PlantParams(**plant_params), theta0)
    theta, theta_dot = plant.theta, plant.theta_dot
    err_max, statuses, xi = 0.0, [], [ctl.xi]
    for k in range(STEPS):
        r = ctl.step(theta, theta_dot)
        c = r.command
        cmd = np.concatenate([c.theta_rad, c.theta_dot_rad_s, c.theta_ddot_rad_s2])
        assert np.all(np.isfinite(cmd)), k
        assert np.all(c.theta_rad >= b.theta_min - ROUNDING) and np.all(c.theta_rad <= b.theta_max + ROUNDING), k
        assert np.all(np.abs(c.theta_dot_rad_s) <= b.theta_dot_max + ROUNDING), k
        assert np.all(np.abs(c.theta_ddot_rad_s2) <= b.theta_ddot_max + ROUNDING), k
        assert safety.violation(b, c.theta_rad, c.theta_dot_rad_s, c.theta_ddot_rad_s2) <= ROUNDING, k
        out = plant.step(c.theta_rad, c.theta_dot_rad_s)
        theta, theta_dot = out.theta.copy(), out.theta_dot.copy()
        p_ref = K.path_point(r.xi, cfg.path_radius_m, cfg.path_z_m, cfg.path_alpha_f_rad)
        err_max = max(err_max, float(np.linalg.norm(out.tip - p_ref)))
        statuses.append(int(r.status))
        xi.append(r.xi)
    assert np.all(np.diff(xi) >= 0.0), "xi went back"
    return dict(err_max_m=err_max, xi_end=ctl.xi, statuses=statuses)


@pytest.fixture(scope="module")
def native_lib(tmp_path_factory):
    from tests.native.controller_harness import build_controller_library

    return build_controller_library(tmp_path_factory.mktemp("native_random"))


@pytest.mark.parametrize("controller", ["python", "native"])
def test_random_bounds_weights_paths_and_plants_never_break_the_hard_bounds(tmp_path, controller, request):
    """Once with the Python controller, once with the native one on the same draws."""
    model = TorqueModel.load(Path(fmu_controller.__file__).with_name("data") / "torque_ann.npz")
    if controller == "native":
        from tests.native.controller_harness import NativeController

        lib = request.getfixturevalue("native_lib")
    rng = np.random.default_rng(SEED)
    started = time.perf_counter()
    cases = []
    for i in range(CONTROLLERS):
        ctl, theta0, drawn = _draw_controller(rng, model)
        if controller == "native":
            ctl = NativeController(lib, ctl.config)
        for j in range(PLANTS_PER_CONTROLLER):
            plant_params = _draw_plant(rng)
            outcome = _run_case(ctl, theta0, plant_params)
            cases.append(dict(case=len(cases), controller=i, controller_config=drawn, plant=plant_params,
                              **outcome))
    wall_s = time.perf_counter() - started

    errors = np.array([c["err_max_m"] for c in cases])
    worst = cases[int(np.argmax(errors))]
    statuses = np.concatenate([c["statuses"] for c in cases])
    solved_share = float(np.mean(np.isin(statuses, SOLVED)))
    started = [c["xi_end"] > XI_STARTED for c in cases]
    summary = {
        "controller": controller, "seed": SEED, "cases": len(cases), "steps_per_case": STEPS, "wall_time_s": round(wall_s, 2),
        "worst_tracking_error_mm": 1e3 * worst["err_max_m"],
        "median_case_max_error_mm": 1e3 * float(np.median(errors)),
        "p90_case_max_error_mm": 1e3 * float(np.quantile(errors, 0.9)),
        "status_counts": {s.name: int(np.sum(statuses == s)) for s in MpcStatus},
        "solved_share": solved_share,
        # A legitimate outcome, not a fault: with a weak speed weight (or strong torque and
        # acceleration weights) the optimum keeps s = 0 from rest for the whole short run.
        "cases_path_not_started": int(len(cases) - sum(started)),
        "xi_end_min_started": min((c["xi_end"] for c, ok in zip(cases, started) if ok), default=None),
        "worst_case": {k: v for k, v in worst.items() if k != "statuses"},
    }
    path = tmp_path / f"random_scenarios_{controller}.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nrandom scenarios ({path}):\n{json.dumps({k: v for k, v in summary.items() if k != 'worst_case'})}\n"
          f"worst case: {json.dumps(summary['worst_case'])}")

    assert summary["worst_tracking_error_mm"] < 1e3 * ERROR_LIMIT_M
    assert summary["status_counts"]["INPUT_INVALID"] == 0
    assert solved_share >= MIN_SOLVED_SHARE, summary["status_counts"]
    for c in cases:
        assert np.mean(np.isin(c["statuses"], SOLVED)) >= MIN_SOLVED_SHARE_PER_LOOP, c["case"]
    assert np.mean(started) >= MIN_STARTED_SHARE, summary["cases_path_not_started"]
    # Whether the path starts depends on the controller's weights, not on the plant it drives.
    for i in range(CONTROLLERS):
        assert len({ok for c, ok in zip(cases, started) if c["controller"] == i}) == 1, f"controller {i}"
