"""The HIL adapter's UDP client: one authenticated session with a robot driver (pure sockets).

:class:`HilLink` opens a session (HELLO with the adapter's nonce, answered by the robot's WELCOME
with its nonce, then its first STATE), then once per communication step sends a COMMAND (the
controller's streamed plan) and takes the newest valid STATE (:meth:`HilLink.exchange`). The
robot ticks on its own clock, so a step never waits for the answer to the command it has just
sent: it takes what has arrived, and waits at most ``reply_timeout_s`` for a state newer than the
last one used. What the robot applied is in the state's echo (applied_step, applied_point).

Per received datagram, in this order (``docs/hil-protocol.md``): size, magic, version (a
version-1 peer is logged once), kind, size of that kind, a key for its session, the tag, finite
numbers, then (without a key only) the robot's address, and the sequence number. Anything else
is dropped and counted by :class:`~cosim.hil.protocol.DropReason`; the ones that could not be
authenticated as new count as ``auth_dropped``. Nothing a peer sends can raise here.

A step without a new state is *stale*: the last good state is returned unchanged (zero-order
hold, its echo included: the controller sees the robot's answer did not advance) and counted.
A link without a new state for ``watchdog_timeout_s`` *trips*: the status latches at
:attr:`LinkStatus.TRIPPED`, a BYE is sent (best effort) and every later exchange reports the
trip; the adapter FMU then fails the step and the master stops the run.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import select
import socket
import time
from typing import Callable, Sequence

from cosim.hil import keys
from cosim.hil.errors import HilConfigError, LinkError
from cosim.hil.link_records import LinkConfig, LinkConfigError, LinkSample, LinkStatus
from cosim.hil.protocol import (AUTH_REASONS, HELLO_KEYED, MAX_SIZE, Bye, Command, DropReason, Flag, Header, Hello,
                                Kind, Point, ProtocolError, State, Welcome, decode, encode)

log = logging.getLogger(__name__)

_RECV_BYTES = MAX_SIZE + 1024  # larger than any valid datagram, so an oversize one is read whole and refused
_HELLO_RESEND_S = 0.1

__all__ = ["HilLink", "LinkConfig", "LinkConfigError", "LinkError", "LinkSample", "LinkStatus"]


def _new_session_id() -> int:
    while True:
        value = int.from_bytes(os.urandom(4), "little")
        if value:
            return value


class HilLink:
    """One UDP session with a robot driver; see the module docstring.

    Args:
        config: the link settings.
        session: the session id (nonzero u32); default a random one.
        clock_ns: monotonic clock in ns (stamps and timeouts; waits use the real one).
        report: ``report(level, message)`` for the link's one-off notices (no key on loopback, a
            version-1 peer); default this module's logger. The adapter FMU passes its FMI log.
    """

    def __init__(self, config: LinkConfig, *, session: int | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 report: Callable[[int, str], None] | None = None) -> None:
        self._report = report if report is not None else log.log
        self.config = config
        self.session = _new_session_id() if session is None else int(session)
        if not 0 < self.session <= 0xFFFFFFFF:
            raise LinkConfigError(f"session: expected a nonzero 32-bit id, got {session!r}")
        self._clock = clock_ns
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._psk = keys.NO_KEY
        self._hello_key = b""
        self._session_key: bytes | None = None
        self._nonce = b""
        self._seq = 0
        self._newest_seq = 0
        self._state: State | None = None
        self._flags = Flag.NONE
        self._last_fresh_ns = 0
        self._rtt_ms = math.nan
        self._v1_logged: set[tuple] = set()
        self.status = LinkStatus.CLOSED
        self.stale_samples = 0
        #: STATE datagrams dropped as duplicate or late, or superseded by a newer one in a step.
        self.late_samples = 0
        #: The protocol version spoken (2 until v3 is negotiated) and the driver's tick, ms.
        self.protocol = 2
        self.tick_ms = 10.0
        #: Datagrams dropped, by DropReason value, plus ``superseded`` (good states a newer one
        #: replaced within one step), ``sent``, ``received``, ``accepted``, ``send_errors``,
        #: ``recv_errors``.
        self.counters: collections.Counter[str] = collections.Counter()

    # --- lifecycle -----------------------------------------------------------------------------

    def open(self, hello: Hello) -> State:
        """Open the session: send HELLO (every 0.1 s, with this session's nonce in place of
        ``hello.nonce``) until the robot's WELCOME and then a STATE of this session arrive.

        Returns the robot's first state. Raises :class:`LinkConfigError` when there is no key and
        the robot is not on loopback, :class:`LinkError` when the host cannot be resolved, the
        socket cannot be opened, or no valid STATE arrives within connect_timeout_s.
        """
        cfg = self.config
        try:
            infos = socket.getaddrinfo(cfg.host, cfg.port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(f"host {cfg.host!r}: cannot resolve it to an IPv4 address: {exc}") from exc
        self._peer = infos[0][4][:2]
        loopback = keys.is_loopback(self._peer[0])
        local = "127.0.0.1" if loopback else ""
        try:
            self._psk = keys.require_key_or_loopback(cfg.psk, local="127.0.0.1" if loopback else "0.0.0.0",
                                                     remote=self._peer[0], who="key_file")
        except HilConfigError as exc:
            raise LinkConfigError(f"{exc} (robot at {cfg.host}:{cfg.port})") from None
        if cfg.psk is None:
            self._report(logging.WARNING, f"HIL link to {self._peer[0]}:{self._peer[1]} has no key file: "
                                          f"unauthenticated, allowed because both ends are loopback")
        self._hello_key = keys.hello_key(self._psk)
        self._nonce = keys.new_nonce()
        hello = Hello(**{**hello.__dict__, "nonce": self._nonce})
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((local, 0))
            sock.setblocking(False)
        except OSError as exc:
            raise LinkError(f"cannot open a UDP socket for {cfg.host}:{cfg.port}: {exc}") from exc
        self._sock = sock
        deadline = self._clock() + int(cfg.connect_timeout_s * 1e9)
        while True:
            self._send(Kind.HELLO, hello, key=self._hello_key)
            resend = min(deadline, self._clock() + int(_HELLO_RESEND_S * 1e9))
            if self._collect(resend):
                self.status = LinkStatus.FRESH
                assert self._state is not None
                return self._state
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
        if self._state is not None and self._session_key is not None:
            self._send(Kind.BYE, Bye())
        self._sock.close()
        self._sock = None
        if self.status != LinkStatus.TRIPPED:
            self.status = LinkStatus.CLOSED

    @property
    def local_address(self) -> tuple[str, int] | None:
        return self._sock.getsockname()[:2] if self._sock is not None else None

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
            hold: send a HOLD command instead (the robot holds its last target with zero velocity
                and discards its plan), e.g. for a non-finite command.

        Raises:
            LinkError: the session is not open.
            ValueError: a point of the wrong length, a non-finite value, too many points.
        """
        if self._sock is None or self._state is None:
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
        self._send(Kind.COMMAND, command, flags=Flag.HOLD if hold else Flag.NONE)
        if self._collect(self._clock() + int(self.config.reply_timeout_s * 1e9)):
            self.status = LinkStatus.FRESH
            return self.sample()
        self.stale_samples += 1
        self.status = LinkStatus.STALE
        if self._clock() - self._last_fresh_ns > self.config.watchdog_timeout_s * 1e9:
            self.status = LinkStatus.TRIPPED
            log.error("HIL link to %s:%d tripped: no new state for %.3f s", *self._peer,
                      (self._clock() - self._last_fresh_ns) / 1e9)
            self._send(Kind.BYE, Bye())
        return self.sample()

    def sample(self) -> LinkSample:
        """The current sample (newest good state, status, counters) without any I/O."""
        if self._state is None:
            raise LinkError("no state yet: the session is not open")
        return LinkSample(state=self._state, status=self.status, truth_valid=bool(self._flags & Flag.TRUTH_VALID),
                          rtt_ms=self._rtt_ms, stale_samples=self.stale_samples,
                          since_fresh_s=(self._clock() - self._last_fresh_ns) / 1e9)

    def drop_summary(self) -> str:
        """``"reason=count, ..."`` over the drop reasons seen (empty when none)."""
        reasons = {r.value for r in DropReason}
        return ", ".join(f"{k}={v}" for k, v in sorted(self.counters.items()) if k in reasons and v)

    def link_counters(self) -> dict[str, object]:
        """The counters of the adapter's ``link_counters`` output (names: docs/hil-protocol.md,
        "Counters"): protocol, the driver's tick (ms), drops (``dropped``: per reason, non-zero
        only), stale and late samples, the driver's own counts from its newest STATE (0 with v2),
        restarts, resumes and steps spent reconnecting."""
        reasons = {r.value for r in DropReason}
        return {"protocol": self.protocol, "tick_ms": self.tick_ms, "auth_dropped": self.auth_dropped,
                "dropped": {k: v for k, v in sorted(self.counters.items()) if k in reasons and v},
                "stale_samples": self.stale_samples, "late_samples": self.late_samples,
                "missed_commands": 0, "interp_clamps": 0, "missed_ticks": 0,
                "restarts": 0, "resumed": 0, "reconnecting_steps": 0}

    @property
    def dropped(self) -> int:
        """Datagrams dropped for any :class:`DropReason`."""
        return sum(self.counters[r.value] for r in DropReason)

    @property
    def auth_dropped(self) -> int:
        """Datagrams dropped because they could not be authenticated as new (forged, replayed, other key)."""
        return sum(self.counters[r.value] for r in AUTH_REASONS)

    # --- internals -----------------------------------------------------------------------------

    def _send(self, kind: Kind, payload, flags: Flag = Flag.NONE, key: bytes | None = None) -> None:
        assert self._sock is not None and self._peer is not None
        self._seq += 1
        key = key if key is not None else self._session_key
        assert key is not None
        data = encode(Header(kind=kind, session=self.session, seq=self._seq, stamp_ns=self._clock(), flags=flags),
                      payload, key)
        try:
            self._sock.sendto(data, self._peer)
            self.counters["sent"] += 1
        except OSError as exc:  # e.g. no route; the watchdog decides whether the link is lost
            self.counters["send_errors"] += 1
            log.debug("HIL send failed: %s", exc)

    def _collect(self, deadline_ns: int) -> bool:
        """Read datagrams until one brings a new state or the deadline passes; then drain what is
        queued. Keeps the newest new state. True if there was one."""
        found = False
        while True:
            wait_s = 0.0 if found else max(0.0, (deadline_ns - self._clock()) / 1e9)
            try:
                ready, _, _ = select.select([self._sock], [], [], wait_s)
            except InterruptedError:  # a signal; the loop re-checks the deadline
                continue
            if not ready:
                return found
            try:
                data, address = self._sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:  # ICMP errors surface here on some systems; not fatal
                self.counters["recv_errors"] += 1
                log.debug("HIL receive failed: %s", exc)
                continue
            self.counters["received"] += 1
            if self._accept(data, tuple(address[:2])):
                if found:  # a newer state replaced one taken in this same call
                    self.counters["superseded"] += 1
                    self.late_samples += 1
                found = True

    def _key_for(self, header: Header) -> bytes | None:
        if header.session != self.session:
            return None
        return self._hello_key if header.kind in HELLO_KEYED else self._session_key

    def _accept(self, data: bytes, address: tuple) -> bool:
        try:
            message = decode(data, self._key_for, accept=(Kind.STATE, Kind.WELCOME))
        except ProtocolError as exc:
            reason = exc.reason
            if (reason == DropReason.UNKNOWN_SESSION and self._session_key is None and exc.header is not None
                    and exc.header.session == self.session):
                reason = DropReason.BEFORE_WELCOME  # our session, its key not known yet: not an attack
            self.counters[reason.value] += 1
            if exc.reason == DropReason.VERSION_1 and address not in self._v1_logged:
                self._v1_logged.add(address)
                self._report(logging.ERROR, f"peer at {address[0]}:{address[1]} speaks HIL protocol v1; this side "
                                            f"speaks v2 (authenticated plan streaming): update the robot driver")
            return False
        header = message.header
        keyed = self._psk != keys.NO_KEY
        if not keyed and address != self._peer:  # without a key the address is all there is
            self.counters[DropReason.FOREIGN_ADDRESS.value] += 1
            return False
        if header.seq <= self._newest_seq:
            if address != self._peer:
                reason = DropReason.REPLAYED  # authentic bytes sent again by someone else
            else:
                reason = DropReason.DUPLICATE if header.seq == self._newest_seq else DropReason.LATE
                if header.kind == Kind.STATE:
                    self.late_samples += 1
            self.counters[reason.value] += 1
            return False
        if header.kind == Kind.WELCOME:
            welcome: Welcome = message.payload  # type: ignore[assignment]
            if welcome.nonce_a != self._nonce:  # a WELCOME to another HELLO of this session id: replayed
                self.counters[DropReason.REPLAYED.value] += 1
                return False
            if self._session_key is not None:
                self.counters[DropReason.STRAY.value] += 1  # the answer to a resent HELLO; the key is set
                self._newest_seq = header.seq
                return False
            self._session_key = keys.session_key(self._psk, self.session, self._nonce, welcome.nonce_r)
            self._newest_seq = header.seq
            return False  # the session is open once its first STATE arrives
        now = self._clock()
        state: State = message.payload  # type: ignore[assignment]
        self._newest_seq = header.seq
        self._state, self._flags = state, header.flags
        self._last_fresh_ns = now
        if state.cmd_seq:
            self._rtt_ms = (now - state.cmd_stamp_ns) / 1e6
        self.counters["accepted"] += 1
        return True
