"""The conformance checks of a streamed plan and of commands that stop (:mod:`cosim.hil.conformance`):
plan entry on the plan clock, following, missed commands, braking past the plan's end, and the
duplicate, old-seq and old-step COMMANDs injected meanwhile. A mixin of the checker's run."""

from __future__ import annotations

import math

from cosim.hil.conformance_result import (FOLLOW_TOLERANCE, LEAD, N_MOTORS, REST_SPEED_RAD_S, counts_per_step,
                                          echo_index, failed, fmt, passed)
from cosim.hil.conformance_motion import Motion, plan_points
from cosim.hil.conformance_probe import ProbeSession
from plant_models.contract import PLAN_POINTS


class PlanChecks:
    """plan_entry, following, missed_commands, braking, duplicate_command, late_seq, late_step."""

    # --- streaming a plan, then stopping ----------------------------------------------------------

    def stream(self, s: ProbeSession, motion: Motion, r_last: int) -> dict:
        """Answer each STATE with the plan for the segment after its boundary (cmd_step =
        applied_step + applied_point + 1; point j = ``motion`` at plan step cmd_step - c0 + j, c0
        the first label) until plan r_last was sent. Returns c0, what was sent (cmd_step -> (seq,
        r)), the index of the first STATE and the motion."""
        sent: dict[int, tuple[int, int]] = {}   # cmd_step -> (seq, r)
        c0: int | None = None
        first_state = len(s.states)
        for _ in range(r_last + 40):
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            label = echo_index(got[2]) + LEAD
            if c0 is None:
                c0 = label
            r = label - c0
            if r > r_last:
                break
            if label in sent:  # a STATE with the same echo as one answered already
                continue
            seq, _, data = self.p.command(s, label, plan_points(motion, r))
            sent[label] = (seq, r)
            self.last_command = data
            if r == r_last:
                break
        return {"c0": c0 if c0 is not None else 0, "sent": sent, "from": first_state, "motion": motion}

    def check_plan_entry(self, run: dict) -> None:
        name = "plan_entry"
        expected = ("applied_step + applied_point advancing exactly with tick, applied_step one of the plans sent, "
                    "echoing point 0, 1 or 2 while a plan is sent every plan step (>= 90 % of STATEs, none beyond 5), "
                    "cmd_seq/cmd_stamp_ns those of the plan echoed")
        s, sent = self.main, run["sent"]
        states = [st for _, _, st in s.states[run["from"]:run["to"]]]
        entered = [st for st in states if st.applied_step in sent]
        problems = []
        if len(entered) < 10:
            problems.append(f"{len(entered)} of {len(states)} STATEs echo a plan sent "
                            f"(echoes {[(st.applied_step, st.applied_point) for st in states[:6]]})")
        for a, b in zip(entered, entered[1:]):
            if echo_index(b) - echo_index(a) != b.tick - a.tick:
                problems.append(f"echo ({a.applied_step}, {a.applied_point}) at tick {a.tick} then "
                                f"({b.applied_step}, {b.applied_point}) at tick {b.tick}")
                break
        label_of = {seq: label for label, (seq, _) in sent.items()}
        for st in entered:
            if st.cmd_seq not in s.sent or s.sent[st.cmd_seq] != st.cmd_stamp_ns:
                problems.append(f"tick {st.tick}: cmd_seq {st.cmd_seq}, cmd_stamp_ns {st.cmd_stamp_ns} not a "
                                f"COMMAND's sent")
                break
            if label_of.get(st.cmd_seq, st.applied_step) != st.applied_step:
                problems.append(f"tick {st.tick}: cmd_seq {st.cmd_seq} is the plan of cmd_step "
                                f"{label_of[st.cmd_seq]}, but the echo is ({st.applied_step}, {st.applied_point}) "
                                f"(cmd_seq must name the COMMAND applied, not the newest received)")
                break
        body = entered[1:]
        if body:  # a plan is used at the first boundary after it arrives: point 0 or 1, 2 when the link is slow
            slow = sum(st.applied_point > 2 for st in body) / len(body)
            worst = max(body, key=lambda st: st.applied_point)
            if slow > 0.1 or worst.applied_point > 5:
                problems.append(f"{slow:.0%} of STATEs beyond point 2, up to ({worst.applied_step}, "
                                f"{worst.applied_point}) at tick {worst.tick}, while a plan was sent every plan step")
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))

    def check_following(self, run: dict) -> None:
        name = "following"
        motion, c0, sent = run["motion"], run["c0"], run["sent"]
        states = [st for _, _, st in self.main.states[run["from"]:run["to"]] if st.applied_step in sent]
        states = states[3:]  # after the first segments (the reference starts off the plan)
        ranges = [max(th[m] for th, _ in motion) - min(th[m] for th, _ in motion) for m in range(N_MOTORS)]
        tol = [FOLLOW_TOLERANCE * rg + 5e-4 for rg in ranges]
        expected = (f"the measured position (corrected by sample_lag_ns) within RMS {fmt(tol)} rad of the plan "
                    f"point echoed")
        if len(states) < 5:
            self.add(failed(name, expected, f"{len(states)} STATEs following the plan"))
            return
        sq = [0.0] * N_MOTORS
        for st in states:
            r = min(echo_index(st) - c0, len(motion) - 1)
            lag_s = st.sample_lag_ns * 1e-9
            for m in range(N_MOTORS):
                sq[m] += (st.theta_rad[m] - st.theta_dot_rad_s[m] * lag_s - motion[r][0][m]) ** 2
        rms = [math.sqrt(v / len(states)) for v in sq]
        ok = all(e <= t for e, t in zip(rms, tol))
        self.add(passed(name, expected, f"RMS {fmt(rms)}") if ok else failed(name, expected, f"RMS {fmt(rms)} rad"))

    def stopped(self, run: dict) -> dict:
        """Commands stopped after the last plan: follow the STATEs until the robot rests past the
        plan's end, injecting a duplicate, an old-seq and an old-step COMMAND meanwhile."""
        s, motion = self.main, run["motion"]
        c_last = max(run["sent"]) if run["sent"] else 0
        last_seq = run["sent"][c_last][0] if run["sent"] else 0
        start = len(s.states)
        injected: dict[str, tuple[int, int]] = {}   # name -> (index in s.states when sent, seq)
        r_last = run["sent"][c_last][1] if run["sent"] else 0
        for k in range(PLAN_POINTS + 60):
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            st = got[2]
            r_next = echo_index(st) + LEAD - run["c0"]
            if k in (3, 4):
                self.p.send(self.last_command)
                injected.setdefault("duplicate_command", (len(s.states), last_seq))
            elif k == 6:
                seq, _, _ = self.p.command(s, echo_index(st) + LEAD, plan_points(motion, r_next),
                                           seq=max(1, last_seq - 1))
                injected["late_seq"] = (len(s.states), seq)
            elif k == 9:
                seq, _, _ = self.p.command(s, c_last - 1, plan_points(motion, r_last - 1))
                injected["late_step"] = (len(s.states), seq)
            if st.applied_point >= PLAN_POINTS + 3 and max(map(abs, st.theta_dot_rad_s)) < REST_SPEED_RAD_S \
                    and k > 12:
                self.p.idle(0.05)
                break
        return {"from": start, "to": len(s.states), "c_last": c_last, "last_seq": last_seq, "injected": injected}

    def check_missed_commands(self, stop: dict) -> None:
        name = "missed_commands"
        expected = (f"after the last plan (cmd_step {stop['c_last']}): echo (cmd_step, j) with j +1 and "
                    f"missed_commands +1 per plan step")
        states = [st for _, _, st in self.main.states[stop["from"]:stop["to"]]]
        states = states[next((k for k, st in enumerate(states) if st.applied_step == stop["c_last"]), len(states)):]
        problems = []
        if len(states) < PLAN_POINTS:
            problems.append(f"{len(states)} STATEs following cmd_step {stop['c_last']}")
        for a, b in zip(states, states[1:]):
            if b.applied_step != stop["c_last"] or b.applied_point - a.applied_point != b.tick - a.tick:
                problems.append(f"echo ({a.applied_step}, {a.applied_point}) at tick {a.tick} then "
                                f"({b.applied_step}, {b.applied_point}) at tick {b.tick}")
                break
        counted = counts_per_step(states, "missed_commands")
        if counted:
            problems.append(counted)
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))

    def check_braking(self, stop: dict) -> None:
        name = "braking"
        expected = (f"the echo past n_points ({PLAN_POINTS}) and every motor's measured speed below "
                    f"{REST_SPEED_RAD_S} rad/s within 0.5 s after the plan's end")
        states = [st for _, _, st in self.main.states[stop["from"]:stop["to"]]]
        past = [st for st in states if st.applied_point >= PLAN_POINTS]
        if not past:
            self.add(failed(name, expected, f"echo up to {max((st.applied_point for st in states), default=None)}"))
            return
        resting = [st for st in past if st.applied_point <= PLAN_POINTS + 50
                   and max(map(abs, st.theta_dot_rad_s)) < REST_SPEED_RAD_S]
        if not resting:
            self.add(failed(name, expected, f"speeds {fmt(past[-1].theta_dot_rad_s)} rad/s at point "
                                           f"{past[-1].applied_point}"))
        else:
            self.add(passed(name, expected))

    def check_injected(self, stop: dict, name: str, what: str) -> None:
        expected = f"{what} not applied: the echo goes on along cmd_step {stop['c_last']}, cmd_seq stays " \
                   f"{stop['last_seq']}" + (", missed_commands +1 per plan step" if name == "duplicate_command" else "")
        if name not in stop["injected"]:
            self.add(failed(name, expected, "not run: too few STATEs after the commands stopped"))
            return
        at, seq = stop["injected"][name]
        window = [st for _, _, st in self.main.states[at:at + 4]]
        problems = []
        for b in window[1:]:
            if (b.cmd_seq, b.applied_step) != (stop["last_seq"], stop["c_last"]):
                problems.append(f"tick {b.tick}: cmd_seq {b.cmd_seq}, echo ({b.applied_step}, {b.applied_point})")
                break
        counted = counts_per_step(window, "missed_commands") if name == "duplicate_command" else None
        if counted:
            problems.append(counted)
        if len(window) < 3:
            problems.append(f"{len(window)} STATEs after it")
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))
