"""The conformance checks of a session's later obligations (:mod:`cosim.hil.conformance`): a forged
COMMAND, HOLD, the RESTART notice, BYE, the counters and (when asked) a driver restart. A mixin
of the checker's run."""

from __future__ import annotations

import os
import time

from cosim.hil import keys
from cosim.hil.conformance_result import (BYE_GRACE_S, LEAD, N_MOTORS, RESTART_NOTICE_GAP_S, REST_SPEED_RAD_S,
                                          echo_index, failed, fmt, passed)
from cosim.hil.conformance_motion import Motion, plan_points, rest_of, rest_plan, swing, toward
from cosim.hil.conformance_probe import ProbeSession, new_session_id
from cosim.hil.protocol import Restart
from plant_models.contract import PLAN_POINTS
from plant_models.params import MOTOR_NAMES


class SessionChecks:
    """wrong_tag, hold, restart_notice, bye, counters, restart."""

    # --- forged tag, HOLD, RESTART notice, BYE ------------------------------------------------------

    def check_wrong_tag(self) -> tuple[Motion, int]:
        """A forged COMMAND (far-ahead seq), then a good one that starts the next motion."""
        name = "wrong_tag"
        s = self.main
        here = s.states[-1][2]
        label = echo_index(here) + LEAD
        expected = ("a COMMAND with a wrong tag (and seq +1000) ignored; the next authentic COMMAND (seq +1) "
                    "entered (its cmd_step echoed)")
        self.p.command(s, label, rest_plan(here.theta_rad), seq=s.seq + 1000, corrupt=True)
        self.p.idle(0.03)
        forged = [st for _, _, st in s.states if st.cmd_seq == s.seq + 1000]
        motion = swing(here.theta_rad, toward(self.origin, here.theta_rad), 60, origin_rad=self.origin)
        cur = s.states[-1][2]
        label = echo_index(cur) + LEAD
        seq, _, _ = self.p.command(s, label, plan_points(motion, 0))
        got = self.p.wait(lambda rx: s.states[-1][2].applied_step == label, self.t)
        if forged:
            self.add(failed(name, expected, "the forged COMMAND was applied"))
        elif got is None:
            st = s.states[-1][2]
            self.add(failed(name, expected, f"the authentic COMMAND after it (seq {seq}, cmd_step {label}) was not "
                                           f"entered (cmd_seq {st.cmd_seq}, echo ({st.applied_step}, "
                                           f"{st.applied_point}))"))
        else:
            self.add(passed(name, expected))
        return motion, label

    def check_hold(self, motion: Motion, c0: int) -> None:
        name = "hold"
        s = self.main
        expected = ("after a HOLD sent while moving: cmd_seq/cmd_stamp_ns of the HOLD echoed, the plan echo "
                    f"frozen, speed below {REST_SPEED_RAD_S} rad/s within 0.5 s; a plan with a lower cmd_step "
                    "not applied; one with a higher cmd_step applied at point 0")
        r = 0
        for _ in range(40):  # go on with the motion until plan 12 (near its top speed)
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            r = echo_index(got[2]) + LEAD - c0
            if r > 12:
                break
            if r >= 1:
                self.p.command(s, c0 + r, plan_points(motion, r))
        hold_step = c0 + r
        seq, stamp, _ = self.p.command(s, hold_step, None, hold=True)
        at = len(s.states)
        self.p.idle(0.5)
        after = [st for _, _, st in s.states[at:]]
        problems = []
        echoed = [st for st in after if st.cmd_seq == seq]
        if not echoed:
            problems.append(f"cmd_seq of the HOLD ({seq}) never echoed ({[st.cmd_seq for st in after[:4]]})")
        else:
            if any(st.cmd_stamp_ns != stamp for st in echoed):
                problems.append("its cmd_stamp_ns not echoed")
            if len({echo_index(st) for st in echoed[1:]}) > 1 or len({st.applied_step for st in echoed}) > 1:
                problems.append(f"the echo moved: {[(st.applied_step, st.applied_point) for st in echoed[:5]]}")
            if max(map(abs, echoed[-1].theta_dot_rad_s)) >= REST_SPEED_RAD_S:
                problems.append(f"speeds {fmt(echoed[-1].theta_dot_rad_s)} rad/s 0.5 s after the HOLD")
        here = s.states[-1][2].theta_rad if s.states else self.origin
        old, _, _ = self.p.command(s, hold_step - 1, rest_plan(here))
        self.p.idle(0.05)
        if any(st.cmd_seq == old for _, _, st in s.states[-3:]):
            problems.append(f"a plan with cmd_step {hold_step - 1} < the HOLD's {hold_step} was applied")
        self.p.command(s, hold_step + 5, rest_plan(here))
        st = self.p.first_state(s, lambda st: st.applied_step == hold_step + 5, self.t)
        if st is None:
            problems.append(f"a plan with cmd_step {hold_step + 5} was not applied")
        elif st.applied_point != 0:
            problems.append(f"the plan after the HOLD echoed ({st.applied_step}, {st.applied_point}), expected "
                            f"({hold_step + 5}, 0)")
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))

    def check_restart_notice(self) -> None:
        name = "restart_notice"
        expected = ("a COMMAND of an unknown session answered by one RESTART (52 bytes, hello-key tag) naming its "
                    "session and seq, with the WELCOME's boot_id, no second one within 50 ms; the session goes on")
        s = self.main
        stranger = ProbeSession(id=new_session_id(), nonce_a=keys.new_nonce())
        key = os.urandom(32)
        n_restarts, n_states = len(self.p.restarts), len(s.states)
        self.p.command(stranger, 1, None, hold=True, seq=77, key=key)
        got = self.p.wait(lambda rx: isinstance(rx.message.payload, Restart), self.t)
        if got is not None:
            first = got.arrival_ns
            for seq in (78, 79, 80):
                self.p.command(stranger, 1, None, hold=True, seq=seq, key=key)
            self.p.poll(first + int((RESTART_NOTICE_GAP_S - 0.01) * 1e9))
        notices = self.p.restarts[n_restarts:]
        problems = []
        if not notices:
            problems.append("no RESTART")
        else:
            _, header, notice = notices[0]
            if (header.session, notice.seen_seq, notice.boot_id) != (stranger.id, 77, self.boot_id):
                problems.append(f"session {header.session:08x} (sent {stranger.id:08x}), seen_seq {notice.seen_seq} "
                                f"(sent 77), boot_id {notice.boot_id.hex()} (WELCOME's {self.boot_id.hex()})")
            if len(notices) > 1:
                problems.append(f"{len(notices)} RESTARTs within 50 ms")
        if len(s.states) <= n_states:
            problems.append("the session's STATEs stopped")
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))

    def check_bye(self) -> None:
        name = "bye"
        s = self.main
        here = s.states[-1][2].theta_rad
        motion = swing(here, toward(self.origin, here), 60, origin_rad=self.origin)
        run = self.stream(s, motion, 4)
        c_last = max(run["sent"]) if run["sent"] else None
        entered = self.p.wait(lambda rx: bool(s.states) and s.states[-1][2].applied_step == c_last, self.t)
        expected = ("after a BYE sent while following a plan: no STATE of that session (after 50 ms); a new session "
                    "finds the robot at rest where following the plan and braking take it")
        if c_last is None or entered is None:
            self.add(failed(name, expected, "not run: the plan before the BYE was not entered"))
            return
        st = s.states[-1][2]
        r_last = run["sent"][c_last][1]
        th_end, v_end = motion[min(r_last + PLAN_POINTS - 1, len(motion) - 1)]
        predicted = rest_of(th_end, v_end)
        at_bye = st.theta_rad
        self.p.bye(s)
        bye_ns = time.monotonic_ns()
        self.p.idle(0.5)
        late = [t for t, _, _ in s.states if t > bye_ns + BYE_GRACE_S * 1e9]
        fresh = self.main = self.p.session()
        self.p.hello(fresh, resume=True)
        self.p.wait(lambda rx: fresh.key is not None, self.t)
        problems = []
        if late:
            problems.append(f"{len(late)} STATEs of the ended session after the BYE")
        if fresh.key is None:
            problems.append("no WELCOME to a new session after the BYE")
        else:
            self.p.command(fresh, 0, None, hold=True)
            first = self.p.next_state(fresh, self.t)
            if first is None:
                problems.append("no STATE of the new session")
            else:
                theta = first[2].theta_rad
                for m in range(N_MOTORS):
                    tol = 0.3 * abs(predicted[m] - at_bye[m]) + 2e-3
                    if abs(theta[m] - predicted[m]) > tol:
                        problems.append(f"motor {MOTOR_NAMES[m]} at {theta[m]:.4f} rad, expected {predicted[m]:.4f} "
                                        f"± {tol:.4f} (it was at {at_bye[m]:.4f} at the BYE)")
                        break
                if max(map(abs, first[2].theta_dot_rad_s)) >= REST_SPEED_RAD_S:
                    problems.append(f"speeds {fmt(first[2].theta_dot_rad_s)} rad/s")
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))

    def check_counters(self) -> None:
        name = "counters"
        expected = ("rejected, clamped, missed_commands, interp_clamps, missed_ticks never decreasing within a "
                    "session; interp_clamps not growing while the first streamed plan was followed (unless ticks were "
                    "missed meanwhile)")
        problems = []
        fields = ("rejected", "clamped", "missed_commands", "interp_clamps", "missed_ticks")
        for s in self.p.sessions.values():
            for (_, _, a), (_, _, b) in zip(s.states, s.states[1:]):
                for f in fields:
                    if getattr(b, f) < getattr(a, f):
                        problems.append(f"{f} {getattr(a, f)} -> {getattr(b, f)} at tick {b.tick}")
        streamed = self.stream_session.states if self.stream_session is not None else []
        clean = [st for _, _, st in streamed[self.clean_from:self.clean_to]]
        # a driver that missed ticks must clamp to catch up (that is what the clamp is for): judged without them
        if len(clean) >= 2 and clean[-1].interp_clamps > clean[0].interp_clamps \
                and clean[-1].missed_ticks == clean[0].missed_ticks:
            problems.append(f"interp_clamps {clean[0].interp_clamps} -> {clean[-1].interp_clamps} while following "
                            f"a consistent plan")
        self.add(failed(name, expected, "; ".join(problems[:3])) if problems else passed(name, expected))

    def check_restart(self) -> None:
        name = "restart"
        expected = ("after the driver restarted: a RESTART naming the old session (whose COMMANDs go on), a resume "
                    "HELLO (RESUME) answered by a WELCOME with a new boot_id, the new session's first STATE of "
                    "tick 0 with applied_step -1")
        old = self.main
        if self.restart_prompt is not None:
            self.restart_prompt(f"restart the driver now (within {self.cfg.restart_wait_s:g} s)")
        deadline = time.monotonic_ns() + int(self.cfg.restart_wait_s * 1e9)
        resumed: ProbeSession | None = None
        step = echo_index(old.states[-1][2]) + 1 if old.states else 0
        next_hello = 0
        while time.monotonic_ns() < deadline and resumed is None:
            now = time.monotonic_ns()
            if old.key is not None:
                self.p.command(old, step, None, hold=True)  # the adapter keeps sending in the old session
            if now >= next_hello:
                trial = self.p.session()
                self.p.hello(trial, resume=True)
                next_hello = now + 20_000_000
            self.p.poll(now + 10_000_000)
            for s in self.p.sessions.values():
                if s is not old and s.key is not None and s.welcomes and s.welcomes[0][2].boot_id != self.boot_id:
                    resumed = s
                    break
        if resumed is None:
            self.add(failed(name, expected, f"no WELCOME with a new boot_id within {self.cfg.restart_wait_s:g} s"))
            return
        new_boot = resumed.welcomes[0][2].boot_id
        notices = [n for _, h, n in self.p.restarts if h.session == old.id and n.boot_id == new_boot]
        self.p.command(resumed, 0, None, hold=True)
        first = self.p.next_state(resumed, self.t)
        if not notices:
            self.add(failed(name, expected, f"no RESTART naming the old session {old.id:08x} with the new boot_id "
                                           f"(the old session's COMMANDs went on every 10 ms)"))
        elif first is None:
            self.add(failed(name, expected, "no STATE of the resumed session"))
        elif (first[2].tick, first[2].applied_step) != (0, -1):
            self.add(failed(name, expected, f"tick {first[2].tick}, applied_step {first[2].applied_step}"))
        else:
            self.add(passed(name, expected, f"boot_id {self.boot_id.hex()} -> {new_boot.hex()}"))
