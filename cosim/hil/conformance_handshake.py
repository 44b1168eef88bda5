"""The conformance checks of the handshake and the session's first STATEs (:mod:`cosim.hil.conformance`):
WELCOME, tick range, HELLO resend, no STATE before the first COMMAND, the first STATE, refusal,
STATE timing and replayed HELLOs. A mixin of the checker's run: ``self.p`` is its
:class:`~cosim.hil.conformance_probe.Probe`, ``self.t`` the answer timeout, ``self.add`` records
a result."""

from __future__ import annotations

import math
from typing import Sequence

from cosim.hil.conformance_result import PLAN_STEP_NS, QUIET_AFTER_WELCOME_S, TICK_NS_RANGE, failed, passed
from cosim.hil.conformance_motion import PLAN_STEP_S
from cosim.hil.conformance_probe import ProbeSession
from cosim.hil.protocol import VERSION_3, Flag, Header, Kind, RefuseReason, State, size_of


class HandshakeChecks:
    """welcome, tick_range, hello_resend, no_state_before_command, first_state, refuse_step,
    state_timing, hello_replay."""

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
            return self.add(failed(name, expected, f"no WELCOME (received and dropped: {drops}; a driver "
                                                  f"with another key answers nothing, and so does one that "
                                                  f"speaks version 2 only)")).passed
        _, header, w = s.welcomes[0]
        if header.flags & Flag.REFUSED or w.refuse_reason:
            return self.add(failed(name, expected, f"REFUSED {bool(header.flags & Flag.REFUSED)}, refuse_reason "
                                                  f"{w.refuse_reason}")).passed
        if header.seq < 1:
            return self.add(failed(name, expected + ", seq >= 1", f"seq {header.seq}")).passed
        self.boot_id, self.tick_ns = w.boot_id, w.tick_ns
        return self.add(passed(name, expected)).passed

    def check_tick_range(self, s: ProbeSession) -> None:
        lo, hi = TICK_NS_RANGE
        tick = s.welcomes[0][2].tick_ns
        expected = f"tick_ns in {lo}..{hi}"
        self.add(passed("tick_range", expected, f"{tick}") if lo <= tick <= hi
                 else failed("tick_range", expected, f"{tick}"))

    def check_hello_resend(self, s: ProbeSession) -> None:
        name = "hello_resend"
        expected = "a resent HELLO (new seq) answered by a WELCOME with a higher seq and the same nonce_r, " \
                   "tick_ns and boot_id"
        n = len(s.welcomes)
        self.p.hello(s)
        self.p.wait(lambda rx: len(s.welcomes) > n, self.t)
        if len(s.welcomes) <= n:
            self.add(failed(name, expected, "no answer"))
            return
        (_, h0, w0), (_, h1, w1) = s.welcomes[0], s.welcomes[n]
        same = (w1.nonce_r, w1.tick_ns, w1.boot_id) == (w0.nonce_r, w0.tick_ns, w0.boot_id)
        if h1.seq <= h0.seq or not same:
            self.add(failed(name, expected, f"seq {h0.seq} then {h1.seq}; nonce_r "
                                           f"{'same' if w1.nonce_r == w0.nonce_r else 'changed'}, tick_ns "
                                           f"{w0.tick_ns}/{w1.tick_ns}, boot_id {w0.boot_id.hex()}/{w1.boot_id.hex()}"))
        else:
            self.add(passed(name, expected))

    def check_no_state_before_command(self) -> None:
        self.p.idle(QUIET_AFTER_WELCOME_S)
        early = [(s.id, len(s.states)) for s in self.p.sessions.values() if s.states]
        expected = f"no STATE in the {QUIET_AFTER_WELCOME_S:g} s after WELCOME, before the first COMMAND"
        self.add(failed("no_state_before_command", expected, f"STATEs {early}") if early
                 else passed("no_state_before_command", expected))

    def check_first_state(self, s: ProbeSession) -> bool:
        name = "first_state"
        seq, stamp, _ = self.p.command(s, 0, None, hold=True)
        expected = (f"a STATE of tick 0 answering the first COMMAND (cmd_seq {seq}) within {self.t:g} s, with "
                    f"applied_step -1 and cmd_seq 0 or {seq}; cmd_seq {seq} and its cmd_stamp_ns echoed by the next "
                    f"STATE, of tick 1 (later only with missed_ticks grown)")
        got = self.p.next_state(s, self.t)
        if got is None:
            return self.add(failed(name, expected, "no STATE")).passed
        st = got[2]
        if st.tick != 0 or st.applied_step != -1 or (st.cmd_seq, st.cmd_stamp_ns) not in ((0, 0), (seq, stamp)):
            return self.add(failed(name, expected, f"tick {st.tick}, applied_step {st.applied_step}, cmd_seq "
                                                  f"{st.cmd_seq}, cmd_stamp_ns {st.cmd_stamp_ns}")).passed
        self.origin = st.theta_rad
        if st.cmd_seq != seq:
            nxt = self.p.next_state(s, self.t)
            skipped = nxt is not None and nxt[2].tick > 1 and nxt[2].missed_ticks > st.missed_ticks
            echoed = nxt is not None and (nxt[2].cmd_seq, nxt[2].cmd_stamp_ns) == (seq, stamp)
            if nxt is None or (nxt[2].tick != 1 and not skipped) or not echoed:
                seen = "no STATE" if nxt is None else (f"tick {nxt[2].tick} (missed_ticks {nxt[2].missed_ticks}), "
                                                       f"cmd_seq {nxt[2].cmd_seq}, cmd_stamp_ns {nxt[2].cmd_stamp_ns}")
                return self.add(failed(name, expected, f"then {seen}")).passed
        return self.add(passed(name, expected)).passed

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
            self.add(failed(name, expected, "no answer"))
            return
        _, header, w = other.welcomes[0]
        if not header.flags & Flag.REFUSED or w.refuse_reason != RefuseReason.STEP_S:
            self.add(failed(name, expected, f"REFUSED {bool(header.flags & Flag.REFUSED)}, refuse_reason "
                                           f"{w.refuse_reason}"))
        elif len(main.states) <= n:
            self.add(failed(name, expected, "the session's STATEs stopped"))
        else:
            self.add(passed(name, expected))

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
            bound = min(2 * self.tick_ns, PLAN_STEP_NS)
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
        self.add(failed(name, expected, "; ".join(problems[:3])) if problems else passed(name, expected))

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
        self.add(failed(name, expected, "; ".join(problems)) if problems else passed(name, expected))
