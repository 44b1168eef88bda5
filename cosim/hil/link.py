"""The HIL adapter's UDP client: an authenticated session with a robot driver, protocol v2 or v3 (pure sockets).

:class:`HilLink` opens a session, then once per communication step sends a COMMAND (the
controller's streamed plan) and takes the newest valid STATE (:meth:`HilLink.exchange`). The
robot ticks on its own clock, so a step never waits for the answer to the command it has just
sent: it takes what has arrived, and waits at most ``reply_timeout_s`` for a state newer than the
last one used. What the robot applied is in the state's echo (applied_step, applied_point).

Opening (``docs/hil-protocol.md``): HELLO with the adapter's nonce, resent every 0.1 s, answered
by the driver's WELCOME with its nonce (both derive the session key). Protocol ``0`` (auto)
sends a v3 and a v2 HELLO at every round, each with its own session id and nonce; the first
valid WELCOME decides the version and the other handshake is abandoned. v2: the driver then
sends its first STATE. v3: the WELCOME also carries the driver's tick (1..10 ms, anything else
is refused here), a refusal (flag REFUSED, a reason) and its boot id; the adapter sends the first
COMMAND of the session at once (a HOLD at initialisation), which makes the session current on
the driver, and the driver's answer is the first STATE. A v3 STATE's measured position is
corrected to the time of the plan point it echoes: theta - theta_dot * sample_lag.

Every received datagram is checked by :class:`cosim.hil.link_transport.LinkTransport` (dropped and
counted by reason; nothing a peer sends can raise here).

A step without a new state is *stale*: the last good state is returned unchanged (zero-order
hold, its echo included: the controller sees the robot's answer did not advance) and counted.
v3 *resume*: no new state for ``resume_after_s``, or an authentic RESTART naming the current
session (a driver that restarted and does not know it), starts a new session: a HELLO with flag
RESUME every 20 ms (a new session id and nonce each round) while the controller's COMMANDs go
on in the old session (a driver that was only slow goes on following them; any new STATE of the
old session ends the resume). Meanwhile the status is :attr:`LinkStatus.RECONNECTING`. On the
new session's WELCOME its first COMMAND is the newest plan, and its STATEs are used from then on.
A RESTART from the same driver process (its boot id unchanged) means another session took the
robot over: no resume then, the watchdog decides.
A link *trips* without a new state for ``watchdog_timeout_s`` (v3 while resuming: after
``reconnect_timeout_s`` of reconnecting): the status latches at :attr:`LinkStatus.TRIPPED`, a BYE
is sent (best effort) and every later exchange reports the trip; the adapter FMU then fails the
step and the master stops the run.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Callable, Sequence

from cosim.hil import keys
from cosim.hil.errors import LinkError
from cosim.hil.link_records import (PROTOCOL_AUTO, LinkConfig, LinkConfigError, LinkSample,  # noqa: F401
                                    LinkStatus)
from cosim.hil.link_transport import LinkSession, LinkTransport, new_session_id
from cosim.hil.protocol import (VERSION, VERSION_3, Bye, Command, DropReason, Flag, Header, Hello, Kind, Point,
                                RefuseReason, Restart, State, Welcome)

log = logging.getLogger(__name__)

_HELLO_RESEND_S = 0.1
_RESUME_HELLO_S = 0.02
#: After a resume with a restarted driver: HOLD is sent until its first state has been published
#: (_HOLD_UNTIL_STATE), and at the exchange after that the controller's commands go through again.
_HOLD_UNTIL_STATE, _RELEASE_NEXT = 1, 2
#: The driver ticks (WELCOME tick_ns) a v3 session accepts: 1 ms to 10 ms.
TICK_NS_RANGE = (1_000_000, 10_000_000)
#: What the adapter sends as brake_decel in a HOLD it makes up itself (points are ignored under HOLD).
_HOLD_BRAKE_DECEL = 10.0
_REFUSALS = {int(RefuseReason.STEP_S): "step_s: the driver serves only a 0.01 s plan step",
             int(RefuseReason.BUSY): "busy: the driver cannot serve now",
             int(RefuseReason.FAULT): "fault: the robot is in a fault"}

__all__ = ["TICK_NS_RANGE", "HilLink", "LinkConfig", "LinkConfigError", "LinkError", "LinkSample", "LinkStatus"]


def refusal_text(reason: int) -> str:
    """What a v3 WELCOME's ``refuse_reason`` means, for a message."""
    return f"reason {reason} ({_REFUSALS.get(reason, 'not a reason this adapter knows')})"


class HilLink(LinkTransport):
    """Sessions with one robot driver; see the module docstring.

    Args:
        config: the link settings.
        session: the id of the first session (nonzero u32; with protocol 0 the v3 handshake's,
            the v2 one gets a random id); default a random one.
        clock_ns: monotonic clock in ns (stamps and timeouts; waits use the real one).
        report: ``report(level, message)`` for the link's one-off notices (no key on loopback, a
            version-1 peer, a resume); default this module's logger. The adapter FMU passes its FMI log.
    """

    def __init__(self, config: LinkConfig, *, session: int | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 report: Callable[[int, str], None] | None = None) -> None:
        super().__init__((VERSION_3, VERSION) if config.protocol == PROTOCOL_AUTO else (config.protocol,), clock_ns,
                         report if report is not None else log.log)
        self.config = config
        self.session = new_session_id() if session is None else int(session)
        if not 0 < self.session <= 0xFFFFFFFF:
            raise LinkConfigError(f"session: expected a nonzero 32-bit id, got {session!r}")
        self._hello: Hello | None = None
        self._last_command: tuple[Command, Flag] | None = None
        self._state: State | None = None
        self._flags = Flag.NONE
        self._last_fresh_ns = 0
        self._rtt_ms = math.nan
        self._reconnecting_since_ns: int | None = None
        self._next_resume_hello_ns = 0
        self._displaced = False
        self._resume_unconfirmed = False
        self._restart_hold = 0  # _HOLD_UNTIL_STATE, _RELEASE_NEXT: see exchange()
        self.status = LinkStatus.CLOSED
        self.stale_samples = 0
        #: The protocol version spoken (set by the first WELCOME) and the driver's tick, ms (v2: 10).
        self.protocol = VERSION_3 if config.protocol == VERSION_3 else VERSION
        self.tick_ms = 10.0
        #: v3: the driver restarts seen (a new boot id in a WELCOME), sessions resumed, steps spent reconnecting.
        self.restarts = 0
        self.resumed = 0
        self.reconnecting_steps = 0
        #: Why the newest handshake was refused (a REFUSED WELCOME, a tick out of range); None if none was.
        self.refusal: str | None = None
        #: Why the link tripped (for the adapter's message); empty until it does.
        self.trip_reason = ""

    # --- lifecycle -----------------------------------------------------------------------------

    def open(self, hello: Hello) -> State:
        """Open the session: send HELLO (every 0.1 s, with the link's own nonce in place of
        ``hello.nonce``; with protocol 0 a v3 and a v2 one) until the robot's WELCOME and then a
        STATE of this session arrive (v3: the first COMMAND, a HOLD, is sent on the WELCOME).

        Returns the robot's first state. Raises :class:`LinkConfigError` when there is no key and
        the robot is not on loopback, :class:`LinkError` when the host cannot be resolved, the
        socket cannot be opened, the driver refuses the session (the message names why), or no
        valid STATE arrives within connect_timeout_s.
        """
        cfg = self.config
        self._connect(cfg)
        self._hello = hello
        for i, version in enumerate(self._versions):
            self._handshake(version, session=self.session if i == 0 else None)
        deadline = self._clock() + int(cfg.connect_timeout_s * 1e9)
        while True:
            if self._current is None:
                for handshake in self._pending:
                    self._send_hello(handshake)
            elif self._current.version == VERSION_3:  # WELCOME came, its first COMMAND (or the STATE) was lost
                self._send_first_command(self._current)
            else:  # v2: WELCOME came, its STATE was lost: a resent HELLO is answered with the state again
                self._send_hello(self._current)
            resend = min(deadline, self._clock() + int(_HELLO_RESEND_S * 1e9))
            if self._collect(resend):
                self.status = LinkStatus.FRESH
                assert self._state is not None
                return self._state
            if self.refusal is not None and self._current is None:
                self.close()
                raise LinkError(f"the robot at {self._peer[0]}:{self._peer[1]} refused the session: {self.refusal}")
            if self._clock() >= deadline:
                self.close()
                hint = (" The robot drops a HELLO it cannot authenticate without answering: both sides need "
                        "the same key file (or none, on loopback)." if self.counters["sent"] else "")
                raise LinkError(f"no STATE from the robot at {self._peer[0]}:{self._peer[1]} within "
                                f"{cfg.connect_timeout_s:g} s of HELLO (is its driver or "
                                f"'python -m cosim emulate --port {cfg.port}' running?); "
                                f"dropped: {self.drop_summary() or 'none'}.{hint}")

    def close(self) -> None:
        """Send BYE (best effort) and close the socket; idempotent."""
        if self._sock is None:
            return
        if self._state is not None and self._current is not None and self._current.key is not None:
            self._send(self._current, Kind.BYE, Bye())
        self._sock.close()
        self._sock = None
        if self.status != LinkStatus.TRIPPED:
            self.status = LinkStatus.CLOSED

    @property
    def reconnecting(self) -> bool:
        return self._reconnecting_since_ns is not None

    # --- one step ------------------------------------------------------------------------------

    def exchange(self, cmd_step: int, t_s: float, points: Sequence[tuple[Sequence[float], Sequence[float]]] | None,
                 brake_decel: float = 10.0, *, hold: bool = False) -> LinkSample:
        """Send the plan for ``cmd_step`` and return the newest good state; see the module docstring.

        Args:
            cmd_step: the controller step the plan belongs to (>= 0).
            t_s: its time, s.
            points: 1..PLAN_POINTS (theta (5, rad), theta_dot (5, rad/s)) pairs; point 0 is the
                command. Ignored (may be None) with ``hold``.
            brake_decel: rad/s² (> 0), what the robot brakes with past the last point.
            hold: send a HOLD command instead (the robot discards its plan; v3 brakes to rest
                and holds there, v2 holds its last target with zero velocity), e.g. for a
                non-finite command.

        Raises:
            LinkError: the session is not open.
            ValueError: a point of the wrong length, a non-finite value, too many points.
        """
        if self._sock is None or self._state is None or self._current is None:
            raise LinkError("exchange before open (or after close)")
        if self.status == LinkStatus.TRIPPED:
            return self.sample()
        if hold:
            zeros = (0.0,) * len(self._state.theta_rad)
            command = Command(cmd_step=cmd_step, t_s=t_s, brake_decel=brake_decel,
                              points=(Point(theta_rad=self._state.theta_rad, theta_dot_rad_s=zeros),))
        else:
            command = Command(cmd_step=cmd_step, t_s=t_s, brake_decel=brake_decel,
                              points=tuple(Point(theta_rad=tuple(th), theta_dot_rad_s=tuple(v)) for th, v in points))
        flags = Flag.HOLD if hold else Flag.NONE
        self._last_command = (command, flags)
        if self._restart_hold == _RELEASE_NEXT:
            self._restart_hold = 0  # this command comes from a controller step that saw the new driver
        if self._restart_hold:
            # A restarted driver, still braking to rest on its own, gets HOLD in place of commands of
            # controller steps that had not yet seen its first state (planned for the old driver).
            flags = Flag.HOLD
        self._send(self._current, Kind.COMMAND, command, flags=flags)  # while resuming: the old session's
        if self.reconnecting:
            self._resume_round()
        if self._collect(self._clock() + int(self.config.reply_timeout_s * 1e9)):
            self.status = LinkStatus.FRESH  # a resume ended with it (a state of the old session or the new one)
            return self.sample()
        self.stale_samples += 1
        now = self._clock()
        since_fresh_s = (now - self._last_fresh_ns) / 1e9
        if not self.reconnecting and self._may_resume() and since_fresh_s > self.config.resume_after_s:
            self._start_resume(f"no new state for {since_fresh_s:.3f} s")
        if self.reconnecting:
            assert self._reconnecting_since_ns is not None
            reconnecting_s = (now - self._reconnecting_since_ns) / 1e9
            if reconnecting_s > self.config.reconnect_timeout_s:
                refused = f"; the newest attempt was refused: {self.refusal}" if self.refusal else ""
                return self._trip(f"reconnecting for {reconnecting_s:.3f} s (reconnect_timeout "
                                  f"{self.config.reconnect_timeout_s:g} s) without a new session{refused}")
            self.status = LinkStatus.RECONNECTING
            self.reconnecting_steps += 1
            return self.sample()
        if since_fresh_s > self.config.watchdog_timeout_s:
            taken = "; another session took the robot over" if self._displaced else ""
            return self._trip(f"no new state for {since_fresh_s:.3f} s (watchdog_timeout "
                              f"{self.config.watchdog_timeout_s:g} s){taken}")
        self.status = LinkStatus.STALE
        return self.sample()

    def sample(self) -> LinkSample:
        """The current sample (newest good state, status, counters) without any I/O."""
        if self._state is None:
            raise LinkError("no state yet: the session is not open")
        return LinkSample(state=self._state, status=self.status, truth_valid=bool(self._flags & Flag.TRUTH_VALID),
                          rtt_ms=self._rtt_ms, stale_samples=self.stale_samples,
                          since_fresh_s=(self._clock() - self._last_fresh_ns) / 1e9)

    def link_counters(self) -> dict[str, object]:
        """The counters of the adapter's ``link_counters`` output (names: docs/hil-protocol.md,
        "Counters"): protocol, the driver's tick (ms), drops (``dropped``: per reason, non-zero
        only), stale and late samples, the driver's own counts from its newest STATE (0 with v2),
        restarts, resumes and steps spent reconnecting."""
        reasons = {r.value for r in DropReason}
        state = self._state
        return {"protocol": self.protocol, "tick_ms": self.tick_ms, "auth_dropped": self.auth_dropped,
                "dropped": {k: v for k, v in sorted(self.counters.items()) if k in reasons and v},
                "stale_samples": self.stale_samples, "late_samples": self.late_samples,
                "missed_commands": state.missed_commands if state is not None else 0,
                "interp_clamps": state.interp_clamps if state is not None else 0,
                "missed_ticks": state.missed_ticks if state is not None else 0,
                "restarts": self.restarts, "resumed": self.resumed, "reconnecting_steps": self.reconnecting_steps}

    # --- sessions ------------------------------------------------------------------------------

    def _send_hello(self, handshake: LinkSession) -> None:
        assert self._hello is not None
        hello = dataclasses.replace(self._hello, nonce=handshake.nonce)
        self._send(handshake, Kind.HELLO, hello, flags=Flag.RESUME if handshake.resume else Flag.NONE)

    def _send_first_command(self, session: LinkSession) -> None:
        """The COMMAND that makes a v3 session current on the driver: the newest plan, or a HOLD
        (cmd_step 0, a zeros point: points are ignored under HOLD) when there is none yet."""
        if self._last_command is not None:
            command, flags = self._last_command
            if self._restart_hold:  # a restarted driver: nothing planned for the old one reaches it
                flags = Flag.HOLD
        else:
            zeros = (0.0,) * 5
            command = Command(cmd_step=0, t_s=0.0, brake_decel=_HOLD_BRAKE_DECEL,
                              points=(Point(theta_rad=zeros, theta_dot_rad_s=zeros),))
            flags = Flag.HOLD
        self._send(session, Kind.COMMAND, command, flags=flags)

    def _may_resume(self) -> bool:
        """v3 resumes (v2 does not: a v2 simulator would restart its plant on a new HELLO)."""
        return self._current is not None and self._current.version == VERSION_3 and not self._displaced

    def _start_resume(self, why: str) -> None:
        self._reconnecting_since_ns = self._clock()
        self._next_resume_hello_ns = self._reconnecting_since_ns
        self.refusal = None
        self.status = LinkStatus.RECONNECTING
        log.warning("HIL link to %s:%d: resuming the session (%s)", *self._peer, why)
        self._resume_round()

    def _resume_round(self) -> None:
        """While reconnecting: a new handshake with RESUME every 20 ms (the previous one abandoned)."""
        now = self._clock()
        if now < self._next_resume_hello_ns:
            return
        self._next_resume_hello_ns = now + int(_RESUME_HELLO_S * 1e9)
        self._pending.clear()  # an earlier round's late WELCOME is stray from now on
        self._send_hello(self._handshake(VERSION_3, resume=True))

    def _switch_to(self, session: LinkSession, welcome: Welcome) -> None:
        """The WELCOME of a pending handshake came: it becomes the current session."""
        previous = self._current
        self._pending.clear()
        self._current = session
        self._versions = (session.version,)  # a datagram of the other version is bad_version from now on
        self.protocol = session.version
        if session.version != VERSION_3:
            return
        self.tick_ms = welcome.tick_ns / 1e6
        session.boot_id = welcome.boot_id
        if previous is not None:
            if previous.boot_id is not None and welcome.boot_id != previous.boot_id:
                self.restarts += 1
                self._restart_hold = _HOLD_UNTIL_STATE
            self._resume_unconfirmed = True  # counted as resumed at the new session's first state
            # the resume goes on until the new session's first STATE: the next round not before resume_after
            self._next_resume_hello_ns = self._clock() + int(self.config.resume_after_s * 1e9)
            log.warning("HIL link to %s:%d: session resumed as %08x (driver %s)", *self._peer, session.session,
                        "restarted" if welcome.boot_id != previous.boot_id else "the same process")
        self._send_first_command(session)

    def _trip(self, reason: str) -> LinkSample:
        self.status = LinkStatus.TRIPPED
        self._reconnecting_since_ns = None
        self.trip_reason = reason
        log.error("HIL link to %s:%d tripped: %s", *self._peer, reason)
        if self._current is not None and self._current.key is not None:
            self._send(self._current, Kind.BYE, Bye())
        return self.sample()

    # --- what the transport hands over ---------------------------------------------------------

    def _on_state(self, header: Header, state: State) -> bool:
        now = self._clock()
        if state.sample_lag_ns:  # v3: the measurement at the plan point's time (the echo's)
            lag_s = state.sample_lag_ns * 1e-9
            state = dataclasses.replace(state, theta_rad=tuple(th - v * lag_s for th, v in
                                                               zip(state.theta_rad, state.theta_dot_rad_s)))
        self._state, self._flags = state, header.flags
        self._last_fresh_ns = now
        if self._resume_unconfirmed:
            self._resume_unconfirmed = False
            self.resumed += 1
        if self._restart_hold == _HOLD_UNTIL_STATE:
            self._restart_hold = _RELEASE_NEXT  # published now: the controller sees it at its next step
        if self.reconnecting:  # any new state ends a resume: a later WELCOME of its handshake is stray
            self._reconnecting_since_ns = None
            self._pending.clear()
        if state.cmd_seq:
            self._rtt_ms = (now - state.cmd_stamp_ns) / 1e6
        return True

    def _on_welcome(self, session: LinkSession, header: Header, welcome: Welcome) -> None:
        if welcome.nonce_a != session.nonce:  # a WELCOME to another HELLO of this session id: replayed
            self.counters[DropReason.REPLAYED.value] += 1
            return
        session.newest_seq = header.seq
        if session.key is not None or session not in self._pending:
            self.counters[DropReason.STRAY.value] += 1  # the answer to a resent HELLO, or an abandoned handshake
            return
        if session.version == VERSION_3:
            problem = None
            if header.flags & Flag.REFUSED:
                problem = refusal_text(welcome.refuse_reason)
            elif not TICK_NS_RANGE[0] <= welcome.tick_ns <= TICK_NS_RANGE[1]:
                problem = (f"its WELCOME gives a driver tick of {welcome.tick_ns} ns ({welcome.tick_ns / 1e6:g} ms); "
                           f"expected 1 ms to 10 ms ({TICK_NS_RANGE[0]} .. {TICK_NS_RANGE[1]} ns)")
            if problem is not None:
                self.counters["refused"] += 1
                self.refusal = problem
                self._pending.remove(session)  # while resuming the next round tries again
                return
        session.key = keys.session_key(self._psk, session.session, session.nonce, welcome.nonce_r, session.version)
        self._switch_to(session, welcome)

    def _on_restart(self, header: Header, restart: Restart) -> None:
        current = self._current
        if current is None or current.version != VERSION_3 or header.session != current.session:
            self.counters[DropReason.STRAY.value] += 1  # names no session of ours that is current
            return
        self.counters["restart_notices"] += 1
        if restart.boot_id == current.boot_id:
            if not self._displaced:  # the same driver process: another session took the robot over
                self._displaced = True
                self._report(logging.WARNING, f"robot at {self._peer[0]}:{self._peer[1]} no longer knows session "
                                              f"{current.session:08x} but did not restart: another session took "
                                              f"the robot over; not resuming")
            return
        if not self.reconnecting and self.status != LinkStatus.TRIPPED and self._state is not None:
            self._start_resume("the driver restarted (RESTART notice)")
