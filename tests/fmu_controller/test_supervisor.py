"""The safety supervisor and the streamed plan: fault injection through the link model, unit checks.

Safety claims are proved by injecting the fault: a stalled motor, a seized joint, a stale burst,
absurd echoes. Each must end in a supervised stop (status 6) within 0.25 s of the injection, with
no streamed point outside the hard bounds or V before or after; normal runs must never trip.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_controller import safety
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc import OFFSET_DECAY_PER_STEP, MpcController
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.supervisor import FaultCode, PlanPoint, Supervisor, SupervisorConfig
from link_model import link_config, run_link, torque_model
from plant_models import kinematics as K
from plant_models import params as P
from plant_models.contract import PLAN_POINTS
from plant_models.paths.trig import Circle

#: 0.25 s at the 10 ms step: the longest a fault may take to trip.
TRIP_STEPS = 25


def _assert_stop(run, at: int, code: FaultCode):
    assert run.fault == code, (run.fault, run.fault_reason)
    assert 0 <= run.fault_step - at <= TRIP_STEPS, (run.fault_step - at, run.fault_reason)
    assert run.halted_step is not None and run.halted_step >= run.fault_step
    assert run.cmd_violation_max <= 1e-9  # before and after the fault, every streamed point
    assert all(s == MpcStatus.SUPERVISED_STOP for s in run.statuses[run.fault_step:])
    assert "at t = " in run.fault_reason and "(sup_" in run.fault_reason


# --- fault injection --------------------------------------------------------------------------------

@pytest.mark.parametrize("motor, at", [(0, 300), (0, 1500), (0, 2600), (3, 150), (3, 300), (1, 100), (2, 100)])
def test_a_stalled_motor_that_is_planned_to_move_ends_in_a_supervised_stop(motor, at):
    """Roll carries the circle all along; the elbows and the wrist move in the first seconds of
    test 2. Frozen, a motor's planned motion never arrives (the MPC alone would re-anchor on it
    every step and crawl)."""
    run, ctl = run_link(steps=at + 120, stall_motor=motor, stall_at=at, after_fault_steps=60)
    _assert_stop(run, at, FaultCode.MOTOR_GAP)
    assert "sup_motion_share" in run.fault_reason and f"motor {'R e1 e2 W j1'.split()[motor]}:" in run.fault_reason
    assert all(s != MpcStatus.SUPERVISED_STOP for s in run.statuses[:at])


def test_a_stalled_motor_the_plan_holds_nearly_still_trips_nothing_and_the_tip_keeps_tracking():
    """The limit of what can be seen: at 5 s of test 2 the wrist is planned to move ~0.05 rad per
    0.25 s, less than the servo's error under timing jitter; frozen there, the MPC reaches the
    path with the other motors (the tip stays within the clean run's error). Not a fault yet."""
    run, _ = run_link(steps=800, stall_motor=3, stall_at=500)
    assert run.fault == 0
    assert run.err_max_m < 2.0e-3 and run.cmd_violation_max <= 1e-9


@pytest.mark.parametrize("motor, at", [(0, 300), (1, 300), (3, 300), (0, 1500), (2, 1500)])
def test_a_seized_joint_ends_in_a_supervised_stop(motor, at):
    """Coulomb friction far beyond the servo's 4.3 mN.m on a moving motor (a slipping or jammed tendon)."""
    run, _ = run_link(steps=at + 120, friction_motor=motor, friction_at=at, friction_nm=0.05, after_fault_steps=60)
    assert run.fault in (FaultCode.MOTOR_GAP, FaultCode.TORQUE, FaultCode.TRACKING)
    _assert_stop(run, at, FaultCode(run.fault))


def test_a_stale_burst_longer_than_the_echo_age_limit_trips():
    limit = SupervisorConfig().echo_age_steps
    run, _ = run_link(steps=400, stale_from=200, stale_len=limit + 5, after_fault_steps=60)
    _assert_stop(run, 200, FaultCode.ECHO_AGE)
    assert run.fault_step == 200 + limit + 1  # age limit+1 at the (limit+2)-th stale step seen
    short, _ = run_link(steps=300, stale_from=200, stale_len=limit - 2)
    assert short.fault == 0, short.fault_reason


def test_a_link_losing_most_states_trips_on_the_stale_rate():
    run, _ = run_link(steps=400, seed=4, p_state=0.65, after_fault_steps=40)
    assert run.fault in (FaultCode.STALE_RATE, FaultCode.ECHO_AGE), run.fault_reason
    assert run.cmd_violation_max <= 1e-9 and run.halted_step is not None


# --- normal runs never trip ---------------------------------------------------------------------------

TABLE2_SETTINGS = {  # test: (tau_max, theta_dot_max, theta_ddot_max, T, s_ref)
    1: (1.0, 10.0, 10.0, 30.0, 1.0), 2: (1.0, 100.0, 100.0, 30.0, 1.0), 4: (0.5, 10.0, 10.0, 30.0, 1.0),
    6: (0.5, 10.0, 10.0, 15.0, 0.85), 7: (0.5, 10.0, 10.0, 15.0, 1.0)}


@pytest.mark.parametrize("test", sorted(TABLE2_SETTINGS))
@pytest.mark.parametrize("link", ["lockstep", "loss20"])
def test_normal_runs_never_trip(test, link):
    tau, vel, acc, period, s_ref = TABLE2_SETTINGS[test]
    cfg = link_config(tau_max_mnm=tau, theta_dot_max_rad_s=vel, theta_ddot_max_rad_s2=acc, path_period_s=period,
                      s_ref=s_ref)
    faults = dict(p_cmd=0.2, p_state=0.2, timing="mixed", seed=test) if link == "loss20" else {}
    run, _ = run_link(steps=1000, config=cfg, **faults)
    assert run.fault == 0, run.fault_reason
    assert run.cmd_violation_max <= 1e-9
    assert run.s_mean > 0.05 and run.xi_end > 0.05  # it moved along the path (T = 15 s runs crawl at first)


# --- the streamed plan ---------------------------------------------------------------------------------

def _controller(**overrides) -> MpcController:
    return MpcController(link_config(**overrides), torque_model())


def _start(ctl):
    cfg = ctl.config
    return K.inverse_kinematics(K.path_point(0.0, cfg.path_radius_m, cfg.path_z_m, cfg.path_alpha_f_rad)), np.zeros(5)


def test_the_stream_is_the_plan_and_past_the_horizon_it_coasts_while_viable():
    ctl = _controller(horizon=4)
    theta, v = _start(ctl)
    for k in range(20):
        r = ctl.step(theta, v, applied_step=k - 1 if k else -1, applied_point=0)
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    assert r.stream_theta_rad.shape == (PLAN_POINTS, 5) and r.cmd_step == 19
    np.testing.assert_array_equal(r.stream_theta_rad[0], r.command.theta_rad)
    np.testing.assert_allclose(r.stream_theta_rad[1:4], r.plan.theta_rad[1:4], atol=1e-6)
    th, w = r.stream_theta_rad[3], r.stream_theta_dot_rad_s[3]
    assert np.abs(w).max() > 0.1  # the plan is moving at its horizon: the continuation must keep it moving
    for j in range(4, PLAN_POINTS):
        th, w = safety.coast_step(ctl.bounds, th, w)
        np.testing.assert_array_equal(r.stream_theta_rad[j], th)
        np.testing.assert_array_equal(r.stream_theta_dot_rad_s[j], w)
        assert safety.violation(ctl.bounds, th, w) <= 0.0  # every coasting point stays viable
    np.testing.assert_array_equal(r.stream_theta_dot_rad_s[-1], r.stream_theta_dot_rad_s[3])  # far from the bounds
    assert ctl.brake_decel == 100.0  # test 2's theta_ddot_max: what the viability rows assume


def test_a_robot_that_ran_ahead_along_the_stream_moves_the_path_and_the_plan_clock_up():
    # A stalled master: the robot followed the last plan for 16 ticks. The next plan must start where
    # the robot is, aim at the path point the robot reached (not pull it back), and say on the plan
    # clock where its points belong, so the robot enters it without stepping back.
    ctl = _controller()
    theta, v = _start(ctl)
    for k in range(40):
        r = ctl.step(theta, v, applied_step=k - 1 if k else -1, applied_point=0, step_index=k)
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    assert r.cmd_step == 39 and np.abs(v).max() > 0.1
    pt = 15
    ahead_theta, ahead_v = r.stream_theta_rad[pt], r.stream_theta_dot_rad_s[pt]
    xi_before = ctl.xi
    after = ctl.step(ahead_theta, ahead_v, applied_step=39, applied_point=pt, step_index=40)
    assert after.status == MpcStatus.OK and after.fault == 0
    assert after.cmd_step == 39 + pt + 1  # the plan clock follows the robot's point
    assert after.xi_measured > xi_before + 10 * (xi_before / 40)  # the point reached lies ~16 steps on
    assert ctl.xi >= after.xi_measured  # the path never goes back behind the robot
    # the new plan starts from the robot's state: one step of its velocity on, not 16 steps back
    assert np.abs(after.command.theta_rad - (ahead_theta + ahead_v * 0.01)).max() < 0.05
    nxt = ctl.step(after.command.theta_rad, after.command.theta_dot_rad_s, applied_step=after.cmd_step,
                   applied_point=0, step_index=41)
    assert nxt.cmd_step == after.cmd_step + 1 and nxt.status == MpcStatus.OK


def _lock_step(ctl, steps):
    """``steps`` lock-step steps from the path's start (the robot applies every command at once)."""
    theta, v = _start(ctl)
    for k in range(steps):
        r = ctl.step(theta, v, applied_step=k - 1 if k else -1, applied_point=0, step_index=k)
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    return r


def test_an_echo_claiming_a_point_no_robot_can_have_reached_is_a_fault_not_a_plan():
    # A driver's garbage: plan 39's point 1000 (long past its end: braked to rest) while the robot
    # measures full speed. Planning from it (the ran-ahead rule) would start from a braked velocity
    # while the robot moves: a velocity jump far beyond the acceleration bound. It is a link fault:
    # a supervised stop, going on from the last command.
    ctl = _controller()
    r = _lock_step(ctl, 40)
    bad = ctl.step(r.command.theta_rad, r.command.theta_dot_rad_s, applied_step=39, applied_point=1000,
                   step_index=40)
    assert bad.status == MpcStatus.SUPERVISED_STOP and bad.fault == FaultCode.ECHO_AGE
    assert "while the measured speed says the robot is not braking there" in bad.fault_reason
    a_max = ctl.bounds.theta_ddot_max
    # the stop goes on from the last command: no velocity jump beyond the bound, every point viable
    assert np.all(np.abs(bad.command.theta_dot_rad_s - r.command.theta_dot_rad_s) <= a_max * 0.01 + 1e-9)
    for j in range(PLAN_POINTS):
        assert safety.violation(ctl.bounds, bad.stream_theta_rad[j], bad.stream_theta_dot_rad_s[j]) <= 0.0


def test_plans_that_stop_reaching_the_robot_stop_it_from_the_stream_it_follows():
    # The uplink dies at step 40: the robot follows plan 39's stream (its echo says so), then brakes
    # past its end, while the controller's own commands run on. The plan age trips the supervisor,
    # and the stop starts where the robot's target is on that stream, not at the last command.
    ctl = _controller()
    r = _lock_step(ctl, 40)
    stream = (r.stream_theta_rad.copy(), r.stream_theta_dot_rad_s.copy())
    limit = ctl.supervisor.config.echo_age_steps
    for j in range(1, limit + 3):
        th = stream[0][min(j, PLAN_POINTS - 1)]
        out = ctl.step(th, stream[1][min(j, PLAN_POINTS - 1)], applied_step=39, applied_point=j,
                       step_index=39 + j)
        if out.fault:
            break
    assert out.status == MpcStatus.SUPERVISED_STOP and "commands do not reach it" in out.fault_reason
    at = out.cmd_step - 1  # the braking plan is labelled to follow the robot's point on plan 39's stream
    assert at == 39 + j  # the point the echo names (ahead of the last command's step 38 + j)
    start = stream[0][at - 39], stream[1][at - 39]
    first = safety.stop_step(ctl.bounds, *safety.project_state(ctl.bounds, *start))
    np.testing.assert_allclose(out.command.theta_rad, first.theta_rad, atol=1e-12)
    np.testing.assert_allclose(out.command.theta_dot_rad_s, first.theta_dot_rad_s, atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_every_streamed_point_is_inside_the_bounds_and_viable_even_on_garbage(seed):
    rng = np.random.default_rng(seed)
    ctl = _controller(theta_dot_max_rad_s=10.0, theta_ddot_max_rad_s2=10.0)
    theta, v = _start(ctl)
    choices = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0]
    for k in range(60):
        th, w, tau = theta.copy(), v.copy(), np.full(6, 0.1)
        if rng.random() < 0.5:
            victim = rng.integers(0, 16)
            value = choices[rng.integers(0, len(choices))]
            (th if victim < 5 else w if victim < 10 else tau)[victim % 5 if victim < 10 else victim - 10] = value
        ks = [k - 1, -5, 2**31 - 1, k + 3, k - 40][rng.integers(0, 5)] if rng.random() < 0.3 else k - 1
        j = [0, -1, 9, 10_000, 2**31 - 1][rng.integers(0, 5)] if rng.random() < 0.3 else 0
        r = ctl.step(th, w, tau_meas=tau, applied_step=ks, applied_point=j, step_index=k)
        for jj in range(PLAN_POINTS):
            assert safety.violation(ctl.bounds, r.stream_theta_rad[jj], r.stream_theta_dot_rad_s[jj]) <= 1e-9
        assert np.all(np.isfinite(r.stream_theta_rad)) and np.all(np.isfinite(r.stream_theta_dot_rad_s))
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    assert r.status == MpcStatus.SUPERVISED_STOP  # the absurd echoes tripped it on the way


def test_brake_ticks_is_the_contracts_braking_law_in_closed_form():
    rng = np.random.default_rng(3)
    dt, decel = 0.01, 10.0
    for _ in range(20):
        theta, v = rng.uniform(-5, 5, 5), rng.uniform(-12, 12, 5)
        th, w = theta.copy(), v.copy()
        for n in range(1, 160):
            a = np.clip(-w / dt, -decel, decel)
            th, w = th + w * dt + 0.5 * a * dt * dt, w + a * dt
            got_t, got_v = safety.brake_ticks(theta, v, decel, dt, n)
            np.testing.assert_allclose(got_t, th, atol=1e-9)
            np.testing.assert_allclose(got_v, w, atol=1e-9)
    got_t, got_v = safety.brake_ticks(theta, v, decel, dt, 2**31 - 1)  # absurd: at rest where it stopped
    np.testing.assert_allclose(got_t, th, atol=1e-9) and np.testing.assert_array_equal(got_v, 0.0)


# --- the handover point from the echo --------------------------------------------------------------------

def test_lock_step_echo_equals_no_echo_and_a_stale_echo_carries_the_decayed_offset():
    a, b = _controller(), _controller()
    theta, v = _start(a)
    first_a = a.step(theta, v, applied_step=-1, applied_point=0, step_index=0)
    first_b = b.step(theta, v)
    np.testing.assert_array_equal(first_a.command.theta_rad, first_b.command.theta_rad)
    reached = first_a.command.theta_rad + 1e-4  # the robot 0.1 mrad ahead of the command
    lock_a = a.step(reached, v, applied_step=0, applied_point=0, step_index=1)
    lock_b = b.step(reached, v)
    np.testing.assert_array_equal(lock_a.command.theta_rad, lock_b.command.theta_rad)
    # A stale state (the one of step 0, echo 0/0) at step 2 (d = 1): the plan starts where the last
    # command leads, offset by the robot's error against the point it had applied, decayed once.
    c = _controller()
    c.step(theta, v, applied_step=-1, step_index=0)
    c.step(reached, v, applied_step=0, applied_point=0, step_index=1)
    last = c._last_command.theta_rad.copy()
    started = []
    orig = c._linearize
    c._linearize = lambda th, w: started.append(th.copy()) or orig(th, w)
    c.step(reached, v, applied_step=0, applied_point=0, step_index=2)
    gain = OFFSET_DECAY_PER_STEP
    np.testing.assert_allclose(started[0], last + gain * (reached - first_a.command.theta_rad), atol=1e-12)


@pytest.mark.parametrize("lag, state_lag", [((2, 2), 1), ((3, 3), 3), ((1, 3), 2), ((2, 4), 2)])
def test_link_delays_of_several_steps_track_as_lock_step_does(lag, state_lag):
    """20-40 ms each way: with the whole old tracking error carried into the plan (the first
    rule), a total delay of 3 steps oscillated to 18-41 mm; decayed, it tracks."""
    run, _ = run_link(steps=600, lag=lag, state_lag=state_lag, seed=2)
    _assert_tracks_clean(run)


def _assert_tracks_clean(run):
    assert run.fault == 0, run.fault_reason
    assert run.err_max_m < 2.0e-3 and run.vcmd_max < 10.0 and run.tau_max_mnm < 1.0
    assert run.cmd_violation_max <= 1e-9


def test_without_echo_and_torques_the_controller_runs_and_the_supervisor_watches_positions():
    ctl = _controller()
    theta, v = _start(ctl)
    for _ in range(50):
        r = ctl.step(theta, v)
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    assert r.status == MpcStatus.OK and r.fault == 0
    far = theta.copy()
    far[3] += 2.0  # the wrist 2 rad from where it was sent
    r = ctl.step(far, v)
    assert r.status == MpcStatus.SUPERVISED_STOP and r.fault == FaultCode.MOTOR_GAP
    for _ in range(30):
        r = ctl.step(theta, v)
    assert r.halted and np.all(r.command.theta_dot_rad_s == 0.0)


# --- the supervisor alone ----------------------------------------------------------------------------------

PATH = (P.PATH_RADIUS_M, P.PATH_Z_M, P.PATH_ALPHA_F_RAD)


def _sup(**kw) -> Supervisor:
    return Supervisor(SupervisorConfig(**kw), Circle(*PATH), 0.01)


def test_torque_needs_consecutive_steps_and_the_fault_latches_with_its_reason():
    sup = _sup(torque_steps=3, torque_limit_mnm=3.0)
    tau_hi, tau_ok = np.full(6, 3.5), np.full(6, 0.2)
    for k, tau in enumerate([tau_hi, tau_hi, tau_ok, tau_hi, tau_hi]):
        assert sup.observe(k, theta_meas=None, tau_meas=tau, echo=(k, 0), point=None, point_known=True) == 0
    assert sup.observe(5, theta_meas=None, tau_meas=tau_hi, echo=(5, 0), point=None,
                       point_known=True) == FaultCode.TORQUE
    assert sup.reason == "torque 3.5 mN.m > 3 mN.m (sup_torque_limit) for 3 steps at t = 0.05 s"
    assert sup.observe(6, theta_meas=None, tau_meas=tau_ok, echo=(6, 0), point=None,
                       point_known=True) == FaultCode.TORQUE  # latched
    sup.reset()
    assert not sup.tripped


def test_tracking_error_names_threshold_and_time():
    sup = _sup()
    theta = K.inverse_kinematics(K.path_point(0.3, *PATH))
    ok = sup.observe(4172, theta_meas=theta, tau_meas=None, echo=None, point=PlanPoint(theta, 0.3), point_known=True)
    assert ok == 0
    off = sup.observe(4173, theta_meas=theta, tau_meas=None, echo=None, point=PlanPoint(theta, 0.32), point_known=True)
    assert off == FaultCode.TRACKING
    assert sup.reason.startswith("tracking error ")
    assert sup.reason.endswith("mm > 2 mm (sup_tracking_error) at t = 41.73 s")


def test_disabled_supervisor_never_trips():
    sup = _sup(enabled=False)
    for k in range(200):
        assert sup.observe(k, theta_meas=np.full(5, 1e9), tau_meas=np.full(6, math.nan), echo=(0, 0), point=None,
                           point_known=False) == 0


@pytest.mark.parametrize("kw, match", [
    (dict(tracking_error_m=0.0), "tracking_error_m: expected a finite number > 0, got 0.0"),
    (dict(motor_gap_rad=math.inf), "motor_gap_rad: expected a finite number > 0"),
    (dict(torque_steps=0), "torque_steps: expected an integer from 1 to 1000"),
    (dict(echo_age_steps=2.5), "echo_age_steps: expected an integer"),
    (dict(stale_rate=1.5), r"stale_rate: expected a number in \(0, 1\], got 1.5"),
    (dict(motion_share=-0.1), r"motion_share: expected a number in \(0, 1\]"),
    (dict(enabled=1), "supervisor enabled: expected True or False"),
])
def test_config_rejects_bad_thresholds_naming_them(kw, match):
    with pytest.raises(MpcConfigError, match=match):
        SupervisorConfig(**kw)


def test_a_fixed_delay_ignores_the_echo_inputs_and_runs_without_tripping():
    """measurement_delay 1: a plant slot that echoes nothing, its echo inputs stuck at their start
    value -1 (in echo mode: a robot that never applies anything, yet moves: a fault)."""
    for delay, tripped in ((1, False), (-1, True)):
        ctl = _controller(measurement_delay_steps=delay)
        theta, v = _start(ctl)
        for _ in range(40):  # a perfect plant one step behind
            r = ctl.step(theta, v, applied_step=-1, applied_point=0)
            theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
        assert (r.fault != 0) is tripped, r.fault_reason
