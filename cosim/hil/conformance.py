"""A conformance checker for HIL robot drivers (protocol version 3), usable on real hardware.

:func:`check_driver` acts as the adapter side (its own small UDP loop on :mod:`cosim.hil.protocol`)
and drives a running driver through the obligations of ``docs/hil-protocol.md``, section "The
driver's obligations", one check per obligation (Gymnasium's ``check_env`` is the model). Each
check gives a :class:`CheckResult`: passed or not, what was expected and what was seen.
``python -m cosim hil-check`` is the command line around it.

The robot moves during the check. Every plan it is sent stays within :data:`MAX_EXCURSION_RAD`
of the position the robot reports at the start, below :data:`MAX_SPEED_RAD_S`, with
constant-acceleration segments of at most :data:`PLAN_ACCEL_RAD_S2` and braking at
:data:`BRAKE_DECEL_RAD_S2`; the plans are built and checked against those bounds before any is
sent (:func:`cosim.hil.conformance_motion.swing`).

The run, in order (later checks need a session, so a failed handshake marks them not run):
handshake (``welcome``, ``tick_range``, ``hello_resend``, ``no_state_before_command``,
``first_state``), ``refuse_step``, ``state_timing``, ``hello_replay``, a streamed plan
(``plan_entry``, ``following``), commands stopped (``missed_commands``, ``braking``, with
``duplicate_command``, ``late_seq`` and ``late_step`` injected meanwhile), ``wrong_tag``,
``hold``, ``restart_notice``, ``bye``, ``counters`` and, when asked, ``restart`` (the user
restarts the driver when prompted).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from cosim.hil import keys
from cosim.hil.conformance_motion import (BRAKE_DECEL_RAD_S2, MAX_EXCURSION_RAD, MAX_SPEED_RAD_S, PLAN_STEP_S,
                                          ConformanceError, Motion, plan_points, rest_of, rest_plan, swing, toward)
from cosim.hil.conformance_probe import Probe, ProbeSession, new_session_id
from cosim.hil.errors import HilConfigError
from cosim.hil.protocol import VERSION_3, Flag, Header, Kind, RefuseReason, Restart, State, size_of
from cosim.hil.spec import DEFAULT_PORT
from plant_models.contract import PLAN_POINTS
from plant_models.params import MOTOR_NAMES

__all__ = ["BRAKE_DECEL_RAD_S2", "CHECK_NAMES", "CheckResult", "CheckerConfig", "ConformanceError",
           "MAX_EXCURSION_RAD", "MAX_SPEED_RAD_S", "check_driver", "swing"]

#: The driver ticks an adapter accepts, ns.
TICK_NS_RANGE = (1_000_000, 10_000_000)
#: Every check, in the order the run reports them.
CHECK_NAMES = ("welcome", "tick_range", "hello_resend", "no_state_before_command", "first_state", "refuse_step",
               "state_timing", "hello_replay", "plan_entry", "following", "missed_commands", "braking",
               "duplicate_command", "late_seq", "late_step", "wrong_tag", "hold", "restart_notice", "bye",
               "counters", "restart")

_REST_SPEED_RAD_S = 0.02   # "at rest": every motor's measured speed below this
_QUIET_AFTER_WELCOME_S = 0.15
_SETTLE_S = 0.1            # after the session opens, before its STATE timing is judged
_PLAN_STEP_NS = 10_000_000
_BYE_GRACE_S = 0.05        # STATEs already in flight when the BYE was sent
_RESTART_NOTICE_GAP_S = 0.05
_FOLLOW_TOLERANCE = 0.2    # following: RMS error at most this share of the planned motion's range (+ 0.5 mrad)
#: A plan answering a STATE of echo index e (applied_step + applied_point) is labelled e + 1: the
#: segment after that STATE's boundary. A driver that decided that segment before it sent the
#: STATE (the usual case) enters the plan one point on at the next boundary; one that decides
#: just after it enters it at point 0. Either way the robot's reference stays on the motion
#: (a label further ahead would be entered early at point 0 by the second kind: a step skipped).
_LEAD = 1
_N = len(MOTOR_NAMES)


@dataclass(frozen=True)
class CheckResult:
    """One obligation's verdict: ``expected`` and ``got`` say what was required and what was seen."""

    name: str
    passed: bool
    expected: str
    got: str

    def line(self) -> str:
        """``PASS name`` or ``FAIL name: expected ..., got ...``."""
        return f"PASS {self.name}" if self.passed else f"FAIL {self.name}: expected {self.expected}, got {self.got}"

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "passed": self.passed, "expected": self.expected, "got": self.got}


@dataclass(frozen=True, kw_only=True)
class CheckerConfig:
    """Where the driver is and how long to wait.

    Attributes:
        host: the driver's IPv4 address or host name.
        port: its UDP port.
        psk: the pre-shared key (:func:`cosim.hil.keys.load_key`); None: no key (loopback only).
        timeout_s: the longest wait for any one answer of the driver, s.
        restart_check: also run the ``restart`` check (the user restarts the driver when prompted).
        restart_wait_s: how long the ``restart`` check waits for the restarted driver, s.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    psk: bytes | None = None
    timeout_s: float = 2.0
    restart_check: bool = False
    restart_wait_s: float = 60.0

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise HilConfigError(f"host: expected an IPv4 address or host name, got {self.host!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise HilConfigError(f"port: expected an integer 1..65535, got {self.port!r}")
        for name in ("timeout_s", "restart_wait_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                               and 0.1 <= value <= 3600):
                raise HilConfigError(f"{name}: expected 0.1..3600 s, got {value!r}")
        if self.psk is not None and not (isinstance(self.psk, bytes) and len(self.psk) >= 16):
            raise HilConfigError(f"psk: expected at least 16 bytes or None, got {type(self.psk).__name__}")

    def __repr__(self) -> str:  # never print the key
        return (f"CheckerConfig(host={self.host!r}, port={self.port}, key={'yes' if self.psk else 'none'}, "
                f"timeout_s={self.timeout_s}, restart_check={self.restart_check})")


def _fmt(values: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in values) + ")"


def _pass(name: str, expected: str, got: str = "as expected") -> CheckResult:
    return CheckResult(name, True, expected, got)


def _fail(name: str, expected: str, got: str) -> CheckResult:
    return CheckResult(name, False, expected, got)


def _counts_per_step(states: Sequence[State], field_name: str) -> str | None:
    """None if ``field_name`` grows by one per plan step over ``states``, or a description of where
    it does not. A band of one is allowed: a driver whose tick does not divide 10 ms may count a
    plan step's decision in the STATE sampled just after its boundary or in the next one."""
    offsets = [getattr(st, field_name) - st.tick for st in states]
    if offsets and max(offsets) - min(offsets) > 1:
        i = next(k for k in range(len(offsets)) if abs(offsets[k] - offsets[0]) > 1)
        a, b = states[0], states[i]
        return f"{field_name} {getattr(a, field_name)} at tick {a.tick} then {getattr(b, field_name)} at tick {b.tick}"
    return None


def _index(state: State) -> int:
    """The plan-clock index of a STATE's echo: applied_step + applied_point."""
    return state.applied_step + state.applied_point


class _Run:
    """One run of the checks against one driver; each ``check_*`` method is one obligation."""

    def __init__(self, config: CheckerConfig, probe: Probe, restart_prompt: Callable[[str], None] | None,
                 report: Callable[[CheckResult], None] | None) -> None:
        self.cfg, self.p = config, probe
        self.restart_prompt = restart_prompt
        self.report = report
        self.results: list[CheckResult] = []
        self.t = config.timeout_s
        self.main: ProbeSession | None = None      # the session the checks run in
        self.earlier: ProbeSession | None = None   # a handshake offered first and never opened
        self.boot_id = b""
        self.tick_ns = 0
        self.origin: tuple[float, ...] = ()
        self.earlier_hello = self.main_hello = b""  # the HELLO datagrams sent, replayed later
        self.last_command = b""                # the newest COMMAND datagram of the stream, repeated later
        # the STATEs (main.states[clean_from:clean_to] of stream_session) in which interp_clamps must not grow
        self.stream_session: ProbeSession | None = None
        self.clean_from = self.clean_to = 0

    def add(self, result: CheckResult) -> CheckResult:
        self.results.append(result)
        if self.report is not None:
            self.report(result)
        return result

    def not_run(self, names: Sequence[str], why: str) -> None:
        for name in names:
            self.add(_fail(name, "the check to run", f"not run: {why}"))

    # --- handshake ----------------------------------------------------------------------------

    def handshake(self) -> bool:
        p = self.p
        self.earlier = p.session()
        self.earlier_hello = p.hello(self.earlier)
        p.wait(lambda rx: bool(self.earlier.welcomes), self.t)
        s = self.main = p.session()
        self.main_hello = p.hello(s)
        p.wait(lambda rx: bool(s.welcomes), self.t)
        if not self.check_welcome(s):
            return False
        self.check_tick_range(s)
        self.check_hello_resend(s)
        self.check_no_state_before_command()
        return self.check_first_state(s)

    def check_welcome(self, s: ProbeSession) -> bool:
        name = "welcome"
        expected = (f"a v3 WELCOME ({size_of(Kind.WELCOME, version=VERSION_3)} bytes, hello-key tag) echoing "
                    f"nonce_a, REFUSED clear, refuse_reason 0, "
                    f"within {self.t:g} s of HELLO")
        if not s.welcomes:
            drops = ", ".join(f"{k}={v}" for k, v in sorted(self.p.dropped.items())) or "nothing"
            return self.add(_fail(name, expected, f"no WELCOME (received and dropped: {drops}; a driver "
                                                  f"with another key answers nothing)")).passed
        _, header, w = s.welcomes[0]
        if header.flags & Flag.REFUSED or w.refuse_reason:
            return self.add(_fail(name, expected, f"REFUSED {bool(header.flags & Flag.REFUSED)}, refuse_reason "
                                                  f"{w.refuse_reason}")).passed
        if header.seq < 1:
            return self.add(_fail(name, expected + ", seq >= 1", f"seq {header.seq}")).passed
        self.boot_id, self.tick_ns = w.boot_id, w.tick_ns
        return self.add(_pass(name, expected)).passed

    def check_tick_range(self, s: ProbeSession) -> None:
        lo, hi = TICK_NS_RANGE
        tick = s.welcomes[0][2].tick_ns
        expected = f"tick_ns in {lo}..{hi}"
        self.add(_pass("tick_range", expected, f"{tick}") if lo <= tick <= hi
                 else _fail("tick_range", expected, f"{tick}"))

    def check_hello_resend(self, s: ProbeSession) -> None:
        name = "hello_resend"
        expected = "a resent HELLO (new seq) answered by a WELCOME with a higher seq and the same nonce_r, " \
                   "tick_ns and boot_id"
        n = len(s.welcomes)
        self.p.hello(s)
        self.p.wait(lambda rx: len(s.welcomes) > n, self.t)
        if len(s.welcomes) <= n:
            self.add(_fail(name, expected, "no answer"))
            return
        (_, h0, w0), (_, h1, w1) = s.welcomes[0], s.welcomes[n]
        same = (w1.nonce_r, w1.tick_ns, w1.boot_id) == (w0.nonce_r, w0.tick_ns, w0.boot_id)
        if h1.seq <= h0.seq or not same:
            self.add(_fail(name, expected, f"seq {h0.seq} then {h1.seq}; nonce_r "
                                           f"{'same' if w1.nonce_r == w0.nonce_r else 'changed'}, tick_ns "
                                           f"{w0.tick_ns}/{w1.tick_ns}, boot_id {w0.boot_id.hex()}/{w1.boot_id.hex()}"))
        else:
            self.add(_pass(name, expected))

    def check_no_state_before_command(self) -> None:
        self.p.idle(_QUIET_AFTER_WELCOME_S)
        early = [(s.id, len(s.states)) for s in self.p.sessions.values() if s.states]
        expected = f"no STATE in the {_QUIET_AFTER_WELCOME_S:g} s after WELCOME, before the first COMMAND"
        self.add(_fail("no_state_before_command", expected, f"STATEs {early}") if early
                 else _pass("no_state_before_command", expected))

    def check_first_state(self, s: ProbeSession) -> bool:
        name = "first_state"
        seq, stamp, _ = self.p.command(s, 0, None, hold=True)
        expected = (f"a STATE of tick 0 answering the first COMMAND (cmd_seq {seq}) within {self.t:g} s, with "
                    f"applied_step -1 and cmd_seq 0 or {seq}; cmd_seq {seq} and its cmd_stamp_ns echoed by the next "
                    f"STATE, of tick 1 (later only with missed_ticks grown)")
        got = self.p.next_state(s, self.t)
        if got is None:
            return self.add(_fail(name, expected, "no STATE")).passed
        st = got[2]
        if st.tick != 0 or st.applied_step != -1 or (st.cmd_seq, st.cmd_stamp_ns) not in ((0, 0), (seq, stamp)):
            return self.add(_fail(name, expected, f"tick {st.tick}, applied_step {st.applied_step}, cmd_seq "
                                                  f"{st.cmd_seq}, cmd_stamp_ns {st.cmd_stamp_ns}")).passed
        self.origin = st.theta_rad
        if st.cmd_seq != seq:
            nxt = self.p.next_state(s, self.t)
            skipped = nxt is not None and nxt[2].tick > 1 and nxt[2].missed_ticks > st.missed_ticks
            if nxt is None or (nxt[2].tick != 1 and not skipped) or (nxt[2].cmd_seq, nxt[2].cmd_stamp_ns) != (seq, stamp):
                seen = "no STATE" if nxt is None else (f"tick {nxt[2].tick} (missed_ticks {nxt[2].missed_ticks}), "
                                                       f"cmd_seq {nxt[2].cmd_seq}, cmd_stamp_ns {nxt[2].cmd_stamp_ns}")
                return self.add(_fail(name, expected, f"then {seen}")).passed
        return self.add(_pass(name, expected)).passed

    # --- refusal, timing, replay ----------------------------------------------------------------

    def check_refuse_step(self) -> None:
        name = "refuse_step"
        expected = "a HELLO with step_s 0.02 answered by a WELCOME with REFUSED and refuse_reason 1; the " \
                   "session's STATEs go on"
        other = self.p.session()
        self.p.hello(other, step_s=0.02)
        main = self.main
        n = len(main.states)
        self.p.wait(lambda rx: bool(other.welcomes), self.t)
        self.p.idle(0.05)
        if not other.welcomes:
            self.add(_fail(name, expected, "no answer"))
            return
        _, header, w = other.welcomes[0]
        if not header.flags & Flag.REFUSED or w.refuse_reason != RefuseReason.STEP_S:
            self.add(_fail(name, expected, f"REFUSED {bool(header.flags & Flag.REFUSED)}, refuse_reason "
                                           f"{w.refuse_reason}"))
        elif len(main.states) <= n:
            self.add(_fail(name, expected, "the session's STATEs stopped"))
        else:
            self.add(_pass(name, expected))

    def check_state_timing(self, states: Sequence[tuple[int, Header, State]]) -> None:
        name = "state_timing"
        expected = ("tick +1 per STATE (more only with missed_ticks growing), t_s = tick*0.01, sample_lag_ns < "
                    "min(2 tick_ns, 10 ms) (unless missed_ticks grew), one STATE per 10 ms on average (9..11 ms)")
        problems = []
        for (_, _, a), (_, _, b) in zip(states, states[1:]):
            d = b.tick - a.tick
            if d < 1 or (d > 1 and b.missed_ticks <= a.missed_ticks):
                problems.append(f"tick {a.tick} -> {b.tick} with missed_ticks {a.missed_ticks} -> {b.missed_ticks}")
        for k, (_, _, st) in enumerate(states):
            if abs(st.t_s - st.tick * PLAN_STEP_S) > 1e-9:
                problems.append(f"tick {st.tick} with t_s {st.t_s!r}")
            # a driver that ran late samples later: missed ticks counted in this STATE or the one before;
            # one late by a fraction of a tick reports the real sample time, up to one tick more
            late = k > 0 and st.missed_ticks > states[max(0, k - 2)][2].missed_ticks
            bound = min(2 * self.tick_ns, _PLAN_STEP_NS)
            if st.sample_lag_ns >= bound and not late:
                problems.append(f"tick {st.tick} with sample_lag_ns {st.sample_lag_ns} >= {bound} and no missed tick")
        if len(states) >= 2:
            span_ms = (states[-1][0] - states[0][0]) / 1e6
            ticks = states[-1][2].tick - states[0][2].tick
            period = span_ms / ticks if ticks else math.inf
            if not 9.0 <= period <= 11.0:
                problems.append(f"{period:.2f} ms per plan step over {span_ms:.0f} ms")
        else:
            problems.append(f"{len(states)} STATEs")
        self.add(_fail(name, expected, "; ".join(problems[:3])) if problems else _pass(name, expected))

    def check_hello_replay(self) -> None:
        name = "hello_replay"
        expected = ("recorded HELLOs (an earlier handshake's and the session's own) replayed earn at most a "
                    "WELCOME each; the session's STATEs go on and its next COMMAND is applied")
        main, earlier = self.main, self.earlier
        n_states, n_earlier = len(main.states), len(earlier.states)
        before = {sid: len(s.welcomes) for sid, s in self.p.sessions.items()}
        restarts = len(self.p.restarts)
        self.p.send(self.earlier_hello)
        self.p.send(self.main_hello)
        self.p.idle(0.1)
        seq, stamp, _ = self.p.command(main, 0, None, hold=True)
        applied = self.p.wait(lambda rx: bool(main.states) and main.states[-1][2].cmd_seq == seq, self.t)
        self.p.idle(0.05)
        welcomes = sum(len(s.welcomes) - before.get(sid, 0) for sid, s in self.p.sessions.items())
        new = main.states[n_states:]
        problems = []
        if welcomes > 2:
            problems.append(f"{welcomes} WELCOMEs")
        if len(earlier.states) > n_earlier:
            problems.append(f"{len(earlier.states) - n_earlier} STATEs of the replayed handshake's session")
        if len(new) < 2 or any(b[2].tick <= a[2].tick for a, b in zip(new, new[1:])) or \
                (new and new[0][2].tick <= main.states[n_states - 1][2].tick):
            problems.append("the session's STATEs did not go on " +
                            f"(ticks {[st.tick for _, _, st in main.states[max(0, n_states - 2):][:8]]})")
        if applied is None:
            problems.append(f"the next COMMAND (seq {seq}) was not applied")
        if len(self.p.restarts) > restarts:
            problems.append("a RESTART notice")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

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
            label = _index(got[2]) + _LEAD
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
            if _index(b) - _index(a) != b.tick - a.tick:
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
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_following(self, run: dict) -> None:
        name = "following"
        motion, c0, sent = run["motion"], run["c0"], run["sent"]
        states = [st for _, _, st in self.main.states[run["from"]:run["to"]] if st.applied_step in sent]
        states = states[3:]  # after the first segments (the reference starts off the plan)
        ranges = [max(th[m] for th, _ in motion) - min(th[m] for th, _ in motion) for m in range(_N)]
        tol = [_FOLLOW_TOLERANCE * rg + 5e-4 for rg in ranges]
        expected = (f"the measured position (corrected by sample_lag_ns) within RMS {_fmt(tol)} rad of the plan "
                    f"point echoed")
        if len(states) < 5:
            self.add(_fail(name, expected, f"{len(states)} STATEs following the plan"))
            return
        sq = [0.0] * _N
        for st in states:
            r = min(_index(st) - c0, len(motion) - 1)
            lag_s = st.sample_lag_ns * 1e-9
            for m in range(_N):
                sq[m] += (st.theta_rad[m] - st.theta_dot_rad_s[m] * lag_s - motion[r][0][m]) ** 2
        rms = [math.sqrt(v / len(states)) for v in sq]
        ok = all(e <= t for e, t in zip(rms, tol))
        self.add(_pass(name, expected, f"RMS {_fmt(rms)}") if ok else _fail(name, expected, f"RMS {_fmt(rms)} rad"))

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
            r_next = _index(st) + _LEAD - run["c0"]
            if k in (3, 4):
                self.p.send(self.last_command)
                injected.setdefault("duplicate_command", (len(s.states), last_seq))
            elif k == 6:
                seq, _, _ = self.p.command(s, _index(st) + _LEAD, plan_points(motion, r_next), seq=max(1, last_seq - 1))
                injected["late_seq"] = (len(s.states), seq)
            elif k == 9:
                seq, _, _ = self.p.command(s, c_last - 1, plan_points(motion, r_last - 1))
                injected["late_step"] = (len(s.states), seq)
            if st.applied_point >= PLAN_POINTS + 3 and max(map(abs, st.theta_dot_rad_s)) < _REST_SPEED_RAD_S \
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
        counted = _counts_per_step(states, "missed_commands")
        if counted:
            problems.append(counted)
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    def check_braking(self, stop: dict) -> None:
        name = "braking"
        expected = (f"the echo past n_points ({PLAN_POINTS}) and every motor's measured speed below "
                    f"{_REST_SPEED_RAD_S} rad/s within 0.5 s after the plan's end")
        states = [st for _, _, st in self.main.states[stop["from"]:stop["to"]]]
        past = [st for st in states if st.applied_point >= PLAN_POINTS]
        if not past:
            self.add(_fail(name, expected, f"echo up to {max((st.applied_point for st in states), default=None)}"))
            return
        resting = [st for st in past if st.applied_point <= PLAN_POINTS + 50
                   and max(map(abs, st.theta_dot_rad_s)) < _REST_SPEED_RAD_S]
        if not resting:
            self.add(_fail(name, expected, f"speeds {_fmt(past[-1].theta_dot_rad_s)} rad/s at point "
                                           f"{past[-1].applied_point}"))
        else:
            self.add(_pass(name, expected))

    def check_injected(self, stop: dict, name: str, what: str) -> None:
        expected = f"{what} not applied: the echo goes on along cmd_step {stop['c_last']}, cmd_seq stays " \
                   f"{stop['last_seq']}" + (", missed_commands +1 per plan step" if name == "duplicate_command" else "")
        if name not in stop["injected"]:
            self.add(_fail(name, expected, "not run: too few STATEs after the commands stopped"))
            return
        at, seq = stop["injected"][name]
        window = [st for _, _, st in self.main.states[at:at + 4]]
        problems = []
        for b in window[1:]:
            if (b.cmd_seq, b.applied_step) != (stop["last_seq"], stop["c_last"]):
                problems.append(f"tick {b.tick}: cmd_seq {b.cmd_seq}, echo ({b.applied_step}, {b.applied_point})")
                break
        counted = _counts_per_step(window, "missed_commands") if name == "duplicate_command" else None
        if counted:
            problems.append(counted)
        if len(window) < 3:
            problems.append(f"{len(window)} STATEs after it")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

    # --- forged tag, HOLD, RESTART notice, BYE ------------------------------------------------------

    def check_wrong_tag(self) -> tuple[Motion, int]:
        """A forged COMMAND (far-ahead seq), then a good one that starts the next motion."""
        name = "wrong_tag"
        s = self.main
        here = s.states[-1][2]
        label = _index(here) + _LEAD
        expected = ("a COMMAND with a wrong tag (and seq +1000) ignored; the next authentic COMMAND (seq +1) "
                    "entered (its cmd_step echoed)")
        self.p.command(s, label, rest_plan(here.theta_rad), seq=s.seq + 1000, corrupt=True)
        self.p.idle(0.03)
        forged = [st for _, _, st in s.states if st.cmd_seq == s.seq + 1000]
        motion = swing(here.theta_rad, toward(self.origin, here.theta_rad), 60, origin_rad=self.origin)
        cur = s.states[-1][2]
        label = _index(cur) + _LEAD
        seq, _, _ = self.p.command(s, label, plan_points(motion, 0))
        got = self.p.wait(lambda rx: s.states[-1][2].applied_step == label, self.t)
        if forged:
            self.add(_fail(name, expected, "the forged COMMAND was applied"))
        elif got is None:
            st = s.states[-1][2]
            self.add(_fail(name, expected, f"the authentic COMMAND after it (seq {seq}, cmd_step {label}) was not "
                                           f"entered (cmd_seq {st.cmd_seq}, echo ({st.applied_step}, "
                                           f"{st.applied_point}))"))
        else:
            self.add(_pass(name, expected))
        return motion, label

    def check_hold(self, motion: Motion, c0: int) -> None:
        name = "hold"
        s = self.main
        expected = ("after a HOLD sent while moving: cmd_seq/cmd_stamp_ns of the HOLD echoed, the plan echo "
                    f"frozen, speed below {_REST_SPEED_RAD_S} rad/s within 0.5 s; a plan with a lower cmd_step "
                    "not applied; one with a higher cmd_step applied at point 0")
        r = 0
        for _ in range(40):  # go on with the motion until plan 12 (near its top speed)
            got = self.p.next_state(s, self.t)
            if got is None:
                break
            r = _index(got[2]) + _LEAD - c0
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
            if len({_index(st) for st in echoed[1:]}) > 1 or len({st.applied_step for st in echoed}) > 1:
                problems.append(f"the echo moved: {[(st.applied_step, st.applied_point) for st in echoed[:5]]}")
            if max(map(abs, echoed[-1].theta_dot_rad_s)) >= _REST_SPEED_RAD_S:
                problems.append(f"speeds {_fmt(echoed[-1].theta_dot_rad_s)} rad/s 0.5 s after the HOLD")
        here = s.states[-1][2].theta_rad if s.states else self.origin
        old, _, _ = self.p.command(s, hold_step - 1, rest_plan(here))
        self.p.idle(0.05)
        if any(st.cmd_seq == old for _, _, st in s.states[-3:]):
            problems.append(f"a plan with cmd_step {hold_step - 1} < the HOLD's {hold_step} was applied")
        newer, _, _ = self.p.command(s, hold_step + 5, rest_plan(here))
        got = self.p.wait(lambda rx: s.states[-1][2].applied_step == hold_step + 5, self.t)
        if got is None:
            problems.append(f"a plan with cmd_step {hold_step + 5} was not applied")
        elif (s.states[-1][2].applied_step, s.states[-1][2].applied_point) != (hold_step + 5, 0):
            st = s.states[-1][2]
            problems.append(f"the plan after the HOLD echoed ({st.applied_step}, {st.applied_point}), expected "
                            f"({hold_step + 5}, 0)")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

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
            self.p.poll(first + int((_RESTART_NOTICE_GAP_S - 0.01) * 1e9))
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
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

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
            self.add(_fail(name, expected, "not run: the plan before the BYE was not entered"))
            return
        st = s.states[-1][2]
        r_last = run["sent"][c_last][1]
        th_end, v_end = motion[min(r_last + PLAN_POINTS - 1, len(motion) - 1)]
        predicted = rest_of(th_end, v_end)
        at_bye = st.theta_rad
        self.p.bye(s)
        bye_ns = time.monotonic_ns()
        self.p.idle(0.5)
        late = [t for t, _, _ in s.states if t > bye_ns + _BYE_GRACE_S * 1e9]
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
                for m in range(_N):
                    tol = 0.3 * abs(predicted[m] - at_bye[m]) + 2e-3
                    if abs(theta[m] - predicted[m]) > tol:
                        problems.append(f"motor {MOTOR_NAMES[m]} at {theta[m]:.4f} rad, expected {predicted[m]:.4f} "
                                        f"± {tol:.4f} (it was at {at_bye[m]:.4f} at the BYE)")
                        break
                if max(map(abs, first[2].theta_dot_rad_s)) >= _REST_SPEED_RAD_S:
                    problems.append(f"speeds {_fmt(first[2].theta_dot_rad_s)} rad/s")
        self.add(_fail(name, expected, "; ".join(problems)) if problems else _pass(name, expected))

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
        self.add(_fail(name, expected, "; ".join(problems[:3])) if problems else _pass(name, expected))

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
        step = _index(old.states[-1][2]) + 1 if old.states else 0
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
            self.add(_fail(name, expected, f"no WELCOME with a new boot_id within {self.cfg.restart_wait_s:g} s"))
            return
        new_boot = resumed.welcomes[0][2].boot_id
        notices = [n for _, h, n in self.p.restarts if h.session == old.id and n.boot_id == new_boot]
        self.p.command(resumed, 0, None, hold=True)
        first = self.p.next_state(resumed, self.t)
        if not notices:
            self.add(_fail(name, expected, f"no RESTART naming the old session {old.id:08x} with the new boot_id "
                                           f"(the old session's COMMANDs went on every 10 ms)"))
        elif first is None:
            self.add(_fail(name, expected, "no STATE of the resumed session"))
        elif (first[2].tick, first[2].applied_step) != (0, -1):
            self.add(_fail(name, expected, f"tick {first[2].tick}, applied_step {first[2].applied_step}"))
        else:
            self.add(_pass(name, expected, f"boot_id {self.boot_id.hex()} -> {new_boot.hex()}"))

    # --- the whole run ------------------------------------------------------------------------------

    def run(self) -> list[CheckResult]:
        if not self.handshake():
            self.not_run([n for n in CHECK_NAMES if n not in {r.name for r in self.results}
                          and (n != "restart" or self.cfg.restart_check)], "no session")
            return self.results
        s = self.main
        self.p.idle(_SETTLE_S)  # a simulator restarts its plant as the session opens: timing is judged after it
        idle_from = len(s.states)
        self.p.idle(0.2)
        self.check_refuse_step()
        self.p.idle(0.2)
        self.check_state_timing(s.states[idle_from:])
        self.check_hello_replay()
        here = s.states[-1][2].theta_rad
        motion = swing(here, toward(self.origin, here), 120, origin_rad=self.origin)
        # stop after plan 34: its last point (index 50) is near the motion's top speed, so braking shows
        run = self.stream(s, motion, 34)
        run["to"] = len(s.states)
        self.stream_session, self.clean_from, self.clean_to = s, run["from"] + 4, run["to"]
        self.check_plan_entry(run)
        self.check_following(run)
        stop = self.stopped(run)
        self.check_missed_commands(stop)
        self.check_braking(stop)
        self.check_injected(stop, "duplicate_command", "exact copies of the newest COMMAND")
        self.check_injected(stop, "late_seq", "an authentic COMMAND with an old seq")
        self.check_injected(stop, "late_step", "an authentic COMMAND with a cmd_step below the newest")
        self.check_hold(*self.check_wrong_tag())
        self.check_restart_notice()
        self.check_bye()
        self.check_counters()
        if self.cfg.restart_check:
            self.check_restart()
        return self.results


def check_driver(config: CheckerConfig, *, restart_prompt: Callable[[str], None] | None = None,
                 report: Callable[[CheckResult], None] | None = None) -> list[CheckResult]:
    """Run every check against the driver at ``config.host:config.port``; see the module docstring.

    Args:
        config: where the driver is, the key, the timeouts, whether to run the restart check.
        restart_prompt: called with a message when the user must restart the driver (the
            ``restart`` check); a test passes a function that restarts it.
        report: called with each result as soon as it is known (the CLI prints it).

    Returns:
        The results in :data:`CHECK_NAMES` order (``restart`` only with ``config.restart_check``).

    Raises:
        ConformanceError: the checker's socket cannot be opened or the host resolved.
        HilConfigError: no key and the driver is not on loopback.
    """
    probe = Probe(config.host, config.port, config.psk)
    try:
        return _Run(config, probe, restart_prompt, report).run()
    finally:
        probe.close()
