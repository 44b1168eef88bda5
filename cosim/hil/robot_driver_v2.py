"""The robot emulator's version-2 driver (:class:`DriverV2`; :class:`cosim.hil.emulator.RobotEmulator`
runs it with ``protocol=2``, and keeps the socket, the fault channels and the counters).

It behaves as ``docs/hil-protocol.md`` (version 2) asks of a robot driver:

- A HELLO with a new adapter nonce opens a session (the latest wins): the emulator answers with
  WELCOME (its own nonce; both derive the session key) and a STATE (tick 0), restarts the plant
  with the HELLO's parameters, then ticks every ``step_s`` on absolute deadlines t_open + j·step_s.
  A HELLO whose nonce it has seen before (a recording) is dropped as replayed.
- Each tick applies the newest COMMAND received since the last tick (point 0 of its plan);
  without a newer one it follows the plan it has (point 1, 2, ...), and past the plan's end it
  brakes with the plan's ``brake_decel`` (:func:`cosim.hil.protocol.brake_step`). Every STATE
  echoes the command's seq and stamp and which plan point was applied (applied_step,
  applied_point). A plan never replaces a newer one. A HOLD command discards the plan and
  holds the last target with zero velocity; so does a tick before the first command.
- With a key, the tag authenticates, not the source address: an authentic new command from
  another address is applied but counted (``foreign_applied``); an authentic old one from
  another address is a replay (``auth_dropped``).
"""

from __future__ import annotations

import collections
import logging
import math
from typing import TYPE_CHECKING

from cosim.hil import keys
from cosim.hil.errors import PlantError
from cosim.hil.protocol import (Command, DropReason, Flag, Header, Hello, Kind, Message, ProtocolError, State,
                                Welcome, decode, encode)
from cosim.hil.robot_session import Session, advance

if TYPE_CHECKING:  # the emulator imports this module
    from cosim.hil.emulator import RobotEmulator

log = logging.getLogger("cosim.hil.emulator")

__all__ = ["DriverV2"]

_MAX_CATCH_UP_TICKS = 5  # further behind than this, the tick clock is re-anchored (counted)
_REMEMBERED_NONCES = 4096  # adapter nonces kept: a recorded HELLO older than this many sessions is not caught


class DriverV2:
    """The version-2 robot behind :class:`~cosim.hil.emulator.RobotEmulator` (see the module docstring)."""

    def __init__(self, emu: "RobotEmulator") -> None:
        self.emu = emu
        self.config = emu.config
        self.counters = emu.counters
        self._clock = emu.now_ns
        self._psk = keys.NO_KEY
        self._hello_key = keys.hello_key(keys.NO_KEY)
        self._session: Session | None = None
        self._next_tick_ns = 0
        self._nonces: collections.deque[bytes] = collections.deque(maxlen=_REMEMBERED_NONCES)
        self._nonce_set: set[bytes] = set()
        self._stall_index = emu.stall_index
        self._stall_theta: float | None = None

    def set_psk(self, psk: bytes) -> None:
        """The pre-shared key the emulator bound with (its hello key follows)."""
        self._psk = psk
        self._hello_key = keys.hello_key(psk)

    def next_event_ns(self) -> int | None:
        """When the next tick is due (None without an open session)."""
        s = self._session
        return self._next_tick_ns if s is not None and s.open else None

    def _send(self, session: Session, kind: Kind, payload, flags: Flag = Flag.NONE,
              key: bytes | None = None) -> None:
        session.out_seq += 1
        header = Header(kind=kind, session=session.session, seq=session.out_seq, stamp_ns=self._clock(), flags=flags)
        data = encode(header, payload, session.key if key is None else key)
        self.emu.enqueue_out(data, session.peer)

    # --- messages ------------------------------------------------------------------------------

    def _key_for(self, header: Header) -> bytes | None:
        if header.kind == Kind.HELLO:
            return self._hello_key
        s = self._session
        return s.key if s is not None and header.session == s.session else None

    def _drop(self, reason: DropReason) -> None:
        self.counters[reason.value] += 1

    def handle(self, data: bytes, address: tuple) -> None:
        """Handle one datagram delivered to the robot (after the fault channel) from ``address``:
        checked in the documented order, then dropped and counted or acted on. Never raises."""
        try:
            message = decode(data, self._key_for, accept=(Kind.HELLO, Kind.COMMAND, Kind.BYE))
        except ProtocolError as exc:
            self._drop(exc.reason)
            self.emu.note_version_1(exc, address)
            return
        kind = message.header.kind
        if kind == Kind.HELLO:
            self._hello(message, address)
            return
        s = self._session
        assert s is not None  # _key_for gave a key only for the current session
        keyed = self._psk != keys.NO_KEY
        foreign = address != s.peer
        if foreign and not keyed:  # without a key the address is all there is
            self._drop(DropReason.FOREIGN_ADDRESS)
            return
        seq = message.header.seq
        if seq <= s.newest_rx_seq:
            if foreign:
                self._drop(DropReason.REPLAYED)  # authentic bytes, sent again from elsewhere
            else:
                self._drop(DropReason.DUPLICATE if seq == s.newest_rx_seq else DropReason.LATE)
            return
        if kind == Kind.BYE:
            s.newest_rx_seq = seq
            s.open = False
            log.info("session %08x closed by BYE", s.session)
            return
        command: Command = message.payload  # type: ignore[assignment]
        if command.cmd_step < s.newest_step:  # an older plan never replaces a newer one
            self._drop(DropReason.LATE)
            return
        s.newest_rx_seq, s.newest_step = seq, command.cmd_step
        s.pending, s.pending_hold = command, bool(message.header.flags & Flag.HOLD)
        s.pending_seq, s.pending_stamp_ns, s.pending_foreign = seq, message.header.stamp_ns, foreign
        s.last_cmd_ns = self._clock()

    def _hello(self, message: Message, peer: tuple[str, int]) -> None:
        hello: Hello = message.payload  # type: ignore[assignment]
        s = self._session
        if s is not None and s.session == message.header.session and s.nonce_a == hello.nonce:
            if peer != s.peer:
                self._drop(DropReason.REPLAYED)  # the current session's HELLO, from someone else
            elif s.open:  # the adapter resends HELLO until it has a state: answer again, do not restart
                self._send(s, Kind.WELCOME, Welcome(nonce_a=s.nonce_a, nonce_r=s.nonce_r), key=self._hello_key)
                self._send_state(s)
            return
        if hello.nonce in self._nonce_set:  # a recorded HELLO: it must not restart anything
            self._drop(DropReason.REPLAYED)
            return
        if not math.isclose(hello.step_s, self.config.step_s, rel_tol=1e-9):
            self.counters["hello_refused"] += 1
            log.error("HELLO from %s:%d refused: step_s %r, this robot ticks at %r s", *peer, hello.step_s,
                      self.config.step_s)
            return
        self._remember(hello.nonce)
        try:
            reading = self.emu.plant.start(hello)
        except PlantError as exc:
            self.counters["hello_refused"] += 1
            log.error("HELLO from %s:%d refused: %s", *peer, exc)
            return
        now = self._clock()
        nonce_r = keys.new_nonce()
        zeros = (0.0,) * len(reading.theta_rad)
        s = Session(session=message.header.session, peer=peer, nonce_a=hello.nonce, nonce_r=nonce_r,
                     key=keys.session_key(self._psk, message.header.session, hello.nonce, nonce_r), opened_ns=now,
                     reading=reading, target_rad=tuple(reading.theta_rad), target_vel=zeros, last_cmd_ns=now)
        self._session = s
        self._stall_theta = None
        self._next_tick_ns = now + int(self.config.step_s * 1e9)
        self.counters["sessions"] += 1
        log.info("session %08x opened by %s:%d", s.session, *peer)
        self._send(s, Kind.WELCOME, Welcome(nonce_a=hello.nonce, nonce_r=nonce_r), key=self._hello_key)
        self._send_state(s)

    def _remember(self, nonce: bytes) -> None:
        if len(self._nonces) == self._nonces.maxlen:
            self._nonce_set.discard(self._nonces[0])
        self._nonces.append(nonce)
        self._nonce_set.add(nonce)

    # --- ticks ---------------------------------------------------------------------------------

    def tick_if_due(self) -> None:
        """Run the ticks that are due (a few late ones in a burst; further behind, re-anchored),
        with everything that has arrived by now delivered first (version 2's robot exactly)."""
        self.emu.release_due()
        s = self._session
        if s is None or not s.open:
            return
        step_ns = int(self.config.step_s * 1e9)
        now = self._clock()
        if now - self._next_tick_ns > _MAX_CATCH_UP_TICKS * step_ns:
            self.counters["tick_overruns"] += 1
            self._next_tick_ns = now
        while self._next_tick_ns <= now and s.open:
            self._tick(s)
            self._next_tick_ns += step_ns

    def _servo_target(self, s: Session) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The target sent to the plant: the chosen one, with a stalled motor frozen where it is."""
        theta, vel = s.target_rad, s.target_vel
        i = self._stall_index
        if i is None or self.config.stall_at_s is None:
            return theta, vel
        if self._stall_theta is None:
            if s.tick * self.config.step_s < self.config.stall_at_s - 1e-9:
                return theta, vel
            self._stall_theta = s.reading.theta_rad[i]
            # the first STATE tick measured with the motor frozen
            self.emu.stall_injected(tick=s.tick + 1, applied_step=s.applied_step)
            log.warning("stall injected: motor %s frozen at %.6g rad from tick %d (session time %.3f s)",
                        self.config.stall_motor, self._stall_theta, s.tick + 1, s.tick * self.config.step_s)
        theta = theta[:i] + (self._stall_theta,) + theta[i + 1:]
        vel = vel[:i] + (0.0,) + vel[i + 1:]
        return theta, vel

    def _tick(self, s: Session) -> None:
        advance(s, self.counters, self.config.step_s)
        theta, vel = self._servo_target(s)
        try:
            s.reading = self.emu.plant.step(theta, vel)
        except PlantError as exc:  # the robot stops answering; the adapter's watchdog ends the run
            self.counters["plant_errors"] += 1
            s.open = False
            log.error("session %08x ended: %s", s.session, exc)
            return
        s.tick += 1
        self.counters["ticks"] += 1
        self._send_state(s)

    def _send_state(self, s: Session) -> None:
        r = s.reading
        holding = self._clock() - s.last_cmd_ns > self.config.hold_after_s * 1e9
        flags = (Flag.TRUTH_VALID if r.truth else Flag.NONE) | (Flag.HOLDING if holding else Flag.NONE)
        state = State(cmd_seq=s.cmd_seq, cmd_stamp_ns=s.cmd_stamp_ns, tick=s.tick,
                      t_s=s.tick * self.config.step_s, theta_rad=r.theta_rad, theta_dot_rad_s=r.theta_dot_rad_s,
                      tau_mnm=r.tau_mnm, q_rad=r.q_rad if r.truth else (0.0,) * len(r.q_rad),
                      tip_m=r.tip_m if r.truth else (0.0,) * len(r.tip_m), rejected=r.rejected, clamped=r.clamped,
                      applied_step=s.applied_step, applied_point=s.point)
        self._send(s, Kind.STATE, state, flags=flags)

