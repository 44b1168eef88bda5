"""Streaming plans to the robot and planning from the point it echoes (the handover point).

The controller sends each plan as PLAN_POINTS points with its command; the robot follows them
when commands are lost and echoes which point of which plan it had applied when it measured.

Where the plan starts (the handover point): the controller keeps the plans it sent, by step
(``PLAN_STORE`` of them), and the robot echoes which point (ks, j) of which plan it had applied
when the state was measured. With d = (k - 1) - (ks + j) plan steps between that point and the
start of this command:
d >= 0: theta0 = c_{k-1}.theta + g_d (theta_meas - P_ks[j].theta), v0 = c_{k-1}.v: the robot's
tracking error at the applied point carried to where the last command leads (d = 0, lock-step:
theta0 = theta_meas). g_d = OFFSET_DECAY_PER_STEP ** d: a position servo closes its error
within a few ticks, and carrying the whole old error (g = 1, the design's first rule) closes a
position loop over the delay: measured in the link model, a total delay of 3 steps (20 ms
each way on the HIL link) made it oscillate to 18-41 mm and the torque bound; with g_d = 0.5**d
every delay up to 6 steps tracks as lock-step does (1.54 mm, same path speed);
d < 0 (the robot ran ahead along the plan while the controller stalled): theta0 = theta_meas,
v0 = P_ks[j].v, and the path parameter moves up to P_ks[j]'s (never back); nothing applied yet (ks = -1): the offset from the first plan's anchor.
The velocity is the plan's (``velocity_anchor="plan"``, always: on a position-servoed plant
the measured velocity trails the command, and switching to it on a threshold of a quantity
the link disturbs made the HIL loop run away) or the measured one, shifted the same way.

The robot's lead on the plan clock. d counts plan steps, and it is the measurement's real age
only while the robot enters each new plan at its point 0. A late master (the ``skip`` overrun
policy) leaves the robot L points ahead along its stream; it then enters every later plan L
points in, for good (the entry rule never steps back), and d reads D - L for a measurement D
steps old. Relabelling from the echo (d < 0) takes back only what the echo shows, which is D
steps old too, so a lead of about D stayed: d = 0, a stale measurement at full gain, and the
oscillation of a 3-step delay (measured in the link model: 930-2540 rad/s2 against a 100 rad/s2
bound, tests/fmu_controller/test_link_lead.py). So the lead is read as a fact of its own: the
echoed point j of a fresh sample is the point the robot entered its plan at plus the ticks it
followed it since; over LEAD_WINDOW fresh samples in a row the smallest j is the lead L. The
next plan is then labelled L steps further on and starts from the robot's stream at that clock
(the last plan sent, L points on: where the robot will be), so the robot enters it at point 0
again and d is the real age again.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fmu_controller import safety
from fmu_controller.mpc_problem import NM
from fmu_controller.mpc_result import MotorCommand
from plant_models.contract import PLAN_POINTS

if TYPE_CHECKING:
    from fmu_controller.mpc import _Plan

#: Sent plans kept for the echo (0.64 s): an echo naming an older one is a link fault. Longer than
#: the supervisor's plan age (sup_echo_age), so a robot that has stopped receiving plans is told
#: apart by that check, with the plan it follows still at hand for the braking stop.
PLAN_STORE = 64
#: Ticks of braking by which a measured speed may trail the braking target of an echoed point past
#: the stream's end (the servo's lag): a faster robot is not braking there, so the echo is no robot's.
BRAKE_LAG_TICKS = 3
#: A stop starts from the robot's echoed stream, not the last command, once the echo names a plan
#: with more than this many plans sent after it (they did not reach the robot).
STREAM_STOP_AGE = 3
#: How much of the robot's tracking error at the applied point is carried per step of delay d
#: into the handover point (gain OFFSET_DECAY_PER_STEP ** d; d = 0: all of it, theta0 = theta_meas).
OFFSET_DECAY_PER_STEP = 0.5
#: Fresh samples in a row whose echoed points must all be LEAD_MIN or more before the robot is
#: taken to lead the plan clock (by the smallest of them). A point past 0 also comes from a lost or
#: late command, but then only for the few steps of a burst (3-5 in the soak): LEAD_WINDOW of them
#: in a row is a lead. Reading one where there is none would make the robot jump ahead.
LEAD_WINDOW = 8
#: The smallest lead that is taken back. Under jitter the robot's clock runs ahead of a plan by that
#: plan's lateness against the fastest delivery so far, so plans are entered at 0 or 1 at random;
#: taking back a lead of 1 would, the next time a plan came fast, make the robot jump a tick ahead.
#: A lead of 1 is left (d = D - 1, a decayed gain still); a late master's lead is 2 and more.
LEAD_MIN = 2


@dataclass(frozen=True)
class SentPlan:
    """A plan as streamed to the robot: points j = 0..PLAN_POINTS-1, each (5,) (theta rad, v rad/s),
    and xi_j, the path parameter each aims at; past its end the robot brakes at ``decel``."""

    theta: np.ndarray  # (PLAN_POINTS, 5)
    v: np.ndarray
    xi: np.ndarray  # (PLAN_POINTS,)
    decel: float
    dt: float
    anchor: np.ndarray  # (5,) the state the plan started from (its theta0)
    seq: int = 0  # how many plans were sent before it: plans sent since = the controller's count - seq

    def point(self, j: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(theta, v, xi, increment over the previous point) of point j >= 0 (beyond the stream:
        the robot's braking continuation)."""
        last = len(self.xi) - 1
        if j <= last:
            before = self.anchor if j == 0 else self.theta[j - 1]
            return self.theta[j], self.v[j], float(self.xi[j]), self.theta[j] - before
        theta, v = safety.brake_ticks(self.theta[last], self.v[last], self.decel, self.dt, j - last)
        before, _ = safety.brake_ticks(self.theta[last], self.v[last], self.decel, self.dt, j - last - 1)
        return theta, v, float(self.xi[last]), theta - before


class PlanStreaming:
    """The plan-streaming part of :class:`~fmu_controller.mpc.MpcController` (a mixin: the state
    is the controller's own, set in its ``reset``): the sent plans ``_sent`` by label, the plan
    clock ``_last_label``, the stream the robot follows ``_robot_stream``, ``_plans_sent``,
    ``_label_ahead``, the lead's evidence ``_lead_js`` (echoed points of fresh samples),
    ``_lead_clock`` (the newest sample's ks + j) and ``_lead_from`` (the first label it counts
    from), and the first plan's ``_first_anchor``, ``_first_xi``."""

    def _plausible(self, echo: tuple[int, int], sent: tuple, v_meas: np.ndarray) -> bool:
        """Whether a robot can be at the echoed point. Inside the stream every point is one the plan
        moves through at the velocity the controller sent. Past its end the robot brakes (at rest,
        eventually, whatever the point count): its measured speed can trail that braking target only
        by the servo's lag, BRAKE_LAG_TICKS ticks of braking. A faster robot is not there; planning
        from that point (a braked velocity while it moves) would break the acceleration bound."""
        if echo[1] < PLAN_POINTS:
            return True
        _, v_point, _, _ = sent
        slack = self.brake_decel * self.config.dt_s * BRAKE_LAG_TICKS
        return bool(np.all(np.abs(v_meas) <= np.abs(v_point) + slack))

    def _lookup(self, echo: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
        """(theta, v, xi, increment) of the plan point the echo names, None if no such plan is stored."""
        if echo is None or echo[1] < 0:
            return None
        plan = self._sent.get(echo[0])
        return None if plan is None else plan.point(echo[1])

    def _handover(self, theta_m: np.ndarray, v_m: np.ndarray, k: int, echo: tuple[int, int] | None,
                  sent: tuple[np.ndarray, np.ndarray, float, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
        """The state this step's plan starts from, from the measurement and the echo (module docstring)."""
        last = self._last_command
        if last is None:  # the first plan: from the measured state
            return theta_m, v_m
        plan_v = self.config.velocity_anchor == "plan"
        c_theta, c_v = last.theta_rad, last.theta_dot_rad_s
        if echo is not None and echo[0] == -1:  # commands sent, none applied yet: the robot stands still
            return theta_m + (c_theta - self._first_anchor), (c_v.copy() if plan_v else v_m)
        if sent is None:
            # No echo (a lock-step plant slot), or an echo naming no stored plan (a link fault the
            # supervisor reports): the measurement is taken as answering the last command.
            return theta_m, (c_v.copy() if plan_v else v_m)
        p_theta, p_v, p_xi, _ = sent
        ahead = self._stream_ahead()
        if ahead is not None and ahead[0] >= echo[0] + echo[1]:
            # The robot leads the plan clock (module docstring): this plan starts where the robot's
            # stream is at the clock it will enter it, with the error carried over the real delay.
            c, a_theta, a_v, a_xi = ahead
            gain = OFFSET_DECAY_PER_STEP ** (c - (echo[0] + echo[1]))
            self._xi = max(self._xi, a_xi)
            return a_theta + gain * (theta_m - p_theta), (a_v.copy() if plan_v else a_v + gain * (v_m - p_v))
        last_label = k - 1 if self._last_label is None else self._last_label
        d = last_label - (echo[0] + echo[1])
        if d == 0:  # the measurement answers the last command (lock-step: c_{k-1} is P_ks[j])
            return theta_m + (c_theta - p_theta), (c_v.copy() if plan_v else v_m + (c_v - p_v))
        if d > 0:
            # c_{k-1} plus the robot's tracking error at the applied point, decayed over the d steps
            # since as the servo closes its loop (module docstring: carried whole, it is a delayed
            # position loop that oscillates once the delay reaches 3 steps).
            gain = OFFSET_DECAY_PER_STEP ** d
            return c_theta + gain * (theta_m - p_theta), (c_v.copy() if plan_v else c_v + gain * (v_m - p_v))
        # d < 0: the robot ran ahead of this step along the streamed plan (the master stalled; past
        # the plan's end it braked). Plan from where it is, and move the path parameter up to the
        # point it reached: a reference behind the robot would pull it back along the path.
        self._xi = max(self._xi, p_xi)
        self._relabel(echo[0] + echo[1] + 1)  # this plan's point 0 follows the robot's point
        return theta_m, (p_v.copy() if plan_v else v_m)

    def _reset_lead(self) -> None:
        """No evidence of a lead, and none of a restart (the controller's reset)."""
        self._lead_js: collections.deque = collections.deque(maxlen=LEAD_WINDOW)
        self._lead_clock: int | None = None
        self._lead_from = -1
        self._echo_seen = False  # an echo has named a stored plan (a later "none applied" is a restart)
        self._restart_wait = False  # after a restart, until the robot stands (mpc_measurement)

    def _relabel(self, label: int) -> None:
        """The next plan is labelled ``label`` at least; the lead is read afresh from the plans
        labelled from there on (older ones still in flight are entered on the old labels)."""
        self._label_ahead = label
        self._lead_from = label
        self._lead_js.clear()

    def _read_lead(self, echo: tuple[int, int]) -> None:
        """Take a fresh sample's echoed point (of a stored plan) as evidence of the robot's lead on
        the plan clock; once LEAD_WINDOW in a row are all LEAD_MIN or more, relabel by the smallest
        (module docstring). A sample no newer than the last one (a held state) is no evidence."""
        ks, j = echo
        if j >= PLAN_POINTS or self._last_label is None or ks < self._lead_from:
            return  # braking past a stream's end, or a plan labelled before the last relabelling
        if self._lead_clock is not None and ks + j <= self._lead_clock:
            return
        self._lead_clock = ks + j
        self._lead_js.append(j)
        if len(self._lead_js) == LEAD_WINDOW and min(self._lead_js) >= LEAD_MIN:
            self._relabel(max(self._label_ahead or 0, self._last_label + 1 + min(self._lead_js)))

    def _stream_ahead(self) -> tuple[int, np.ndarray, np.ndarray, float] | None:
        """(c, theta, v, xi): the point of the last plan sent at plan clock c = the pending label - 1,
        when a relabelling for the robot's lead has put it past the last label; else None."""
        if self._label_ahead is None or self._last_label is None or self._label_ahead - 1 <= self._last_label:
            return None
        plan = self._sent.get(self._last_label)
        if plan is None:
            return None
        c = self._label_ahead - 1
        theta, v, xi, _ = plan.point(c - self._last_label)
        return c, theta, v, xi

    def _robot_target(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the robot's target is at the plan clock's next step, for a stop. While the echo
        trails the last plan sent by a normal delay (STREAM_STOP_AGE): the last command. When it
        names an older plan (the later ones did not reach the robot, which follows that stream or
        brakes past its end): the point of that stream at the last command's step, labelled so that
        the robot enters the braking plan at its point 0."""
        last = self._last_command
        if self._robot_stream is None or self._last_label is None:
            return last.theta_rad, last.theta_dot_rad_s
        ks, j, plan = self._robot_stream
        if self._plans_sent - 1 - plan.seq <= STREAM_STOP_AGE:
            # the echo trails the last plans by a normal link delay: they are taken to have reached
            # it, and it is where their stream is at the pending label (the robot's lead) if one is
            ahead = self._stream_ahead()
            if ahead is not None:
                return ahead[1], ahead[2]
            return last.theta_rad, last.theta_dot_rad_s
        at = max(self._last_label, ks + j)
        theta, v, _, _ = plan.point(at - ks)
        self._relabel(at + 1)
        return theta, v

    def _ahead(self, theta_m: np.ndarray, v_m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The measured state advanced over the commands still on their way (module docstring);
        None when there are none (no delay configured, or no command sent yet)."""
        d = min(self.config.measurement_delay_steps, len(self._increments))
        if d == 0:
            return None
        recent = list(self._increments)[-d:]
        return theta_m + sum(dt for dt, _ in recent), v_m + sum(dv for _, dv in recent)

    def _next_label(self, k: int) -> int:
        """The plan-clock label of step k's command (one past the last label at least, and past the
        robot's point after it ran ahead)."""
        label = k if self._last_label is None else max(k, self._last_label + 1)
        if self._label_ahead is not None:
            label, self._label_ahead = max(label, self._label_ahead), None
        return label

    def _keep_sent(self, label: int, stream_theta: np.ndarray, stream_v: np.ndarray, stream_xi: np.ndarray,
                   anchor: np.ndarray, braking: bool) -> None:
        """Store the plan sent with label ``label`` (the newest PLAN_STORE are kept). ``braking``: a
        stop without a solve, which the robot is taken to follow until an echo says otherwise, so
        the next stop goes on from it instead of starting over from an older stream."""
        self._sent[label] = SentPlan(stream_theta, stream_v, stream_xi, self.brake_decel, self.config.dt_s,
                                     anchor.copy(), self._plans_sent)
        self._plans_sent += 1
        self._sent.move_to_end(label)
        if braking:
            self._robot_stream = (label, 0, self._sent[label])
        while len(self._sent) > PLAN_STORE:
            self._sent.popitem(last=False)

    def _stream(self, plan: _Plan, command: MotorCommand, *, coast: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The PLAN_POINTS points streamed with ``command`` (point 0): the plan's later states,
        past the horizon its coasting continuation (safety.coast_step: the last velocity while it
        stays viable, so a robot bridging a stalled master keeps moving along the path instead of
        stopping and restarting), every point inside the bounds and V (a checked plan is only
        within feasibility_tol of them); xi goes on at the last step's rate. (P, 5), (P, 5), (P,)."""
        n_plan = min(self.n, PLAN_POINTS)
        theta = np.empty((PLAN_POINTS, NM))
        v = np.empty((PLAN_POINTS, NM))
        theta[:n_plan], v[:n_plan] = plan.theta[:n_plan], plan.v[:n_plan]
        theta[0], v[0] = command.theta_rad, command.theta_dot_rad_s
        theta, v = safety.viable_stream(self.bounds, theta[:n_plan], v[:n_plan])
        if n_plan < PLAN_POINTS:
            tail_t, tail_v = [theta[-1]], [v[-1]]
            for _ in range(PLAN_POINTS - n_plan):
                if coast:
                    nxt = safety.coast_step(self.bounds, tail_t[-1], tail_v[-1])
                else:
                    cmd = safety.stop_step(self.bounds, tail_t[-1], tail_v[-1])
                    nxt = (cmd.theta_rad, cmd.theta_dot_rad_s)
                tail_t.append(nxt[0])
                tail_v.append(nxt[1])
            theta = np.vstack([theta] + tail_t[1:])
            v = np.vstack([v] + tail_v[1:])
        xi = np.empty(PLAN_POINTS)
        xi[:n_plan] = plan.xi[:n_plan]
        # The path goes on at this step's rate (self._xi is still its start): the plan's far end
        # may run s up toward s_ref, which the coasting velocities do not follow.
        rate = float(plan.xi[0] - self._xi) if coast else 0.0
        xi[n_plan:] = np.minimum(plan.xi[n_plan - 1] + max(rate, 0.0) * np.arange(1, PLAN_POINTS - n_plan + 1), 1.0)
        return theta, v, xi


def echo_pair(applied_step: Any, applied_point: Any) -> tuple[int, int] | None:
    """The echo as a pair of ints; None without one. A value that is no whole number (NaN, inf,
    1.5 from a careless caller) becomes (-2, -1): an echo naming no plan, which the supervisor reports."""
    if applied_step is None:
        return None
    try:
        ks, j = float(applied_step), float(applied_point)
    except (TypeError, ValueError):
        return -2, -1
    if not (math.isfinite(ks) and math.isfinite(j) and ks.is_integer() and j.is_integer()):
        return -2, -1
    return int(ks), int(j)
