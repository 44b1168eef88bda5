"""The robot emulator: the simulated plant behind the HIL protocol (version 3 by default, or 2),
ticking on the wall clock.

``python -m cosim emulate`` runs :class:`RobotEmulator` with :class:`FmuPlant`
(``MicroIgesPlant.fmu`` through fmpy; with a driver tick other than 10 ms, :class:`ModelPlant`,
the model the FMU wraps, in process). With ``protocol=3`` the robot is
:class:`cosim.hil.robot_driver.DriverV3` (sessions open on their first COMMAND, the driver's own
tick with an interpolated reference, RESTART notices, simulated driver restarts); this class
keeps the socket, the fault channels and the counters. With ``protocol=2`` it behaves as
``docs/hil-protocol.md`` (v2) asks of a robot driver:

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

Fault injection (:class:`FaultConfig`, seeded, each direction independently): loss, burst
loss, delay with jitter, reordering, duplication; and a stalled motor (:class:`EmulatorConfig`
``stall_motor``/``stall_at_s``: from then on that motor's servo target is frozen where it is).
``tap_port`` copies every datagram delivered to the robot to 127.0.0.1:tap_port (a sniffer for
forgery tests). :meth:`RobotEmulator.summary_dict` gives the counters the soak reads.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import logging
import math
import random
import select
import socket
import time
from pathlib import Path
from typing import Any, Callable

from cosim.hil import emulator_summary, keys
from cosim.hil.emulated_plant import EmulatedPlant, FmuPlant, ModelPlant, PlantReading
from cosim.hil.emulator_config import EmulatorConfig, EmulatorConfigError, FaultConfig
from cosim.hil.errors import HilError, PlantError
from cosim.hil.fault_channel import FaultyChannel
from cosim.hil.protocol import (MAX_SIZE, Command, DropReason, Flag, Header, Hello, Kind, Message,
                                ProtocolError, State, Welcome, decode, encode)
from cosim.hil.robot_driver import DriverV3
from cosim.hil.robot_session import Session, advance
from plant_models.params import MOTOR_NAMES

log = logging.getLogger(__name__)

__all__ = ["EmulatedPlant", "EmulatorConfig", "EmulatorConfigError", "FaultConfig", "FaultyChannel", "FmuPlant",
           "ModelPlant", "PlantError", "PlantReading", "RobotEmulator"]

_RECV_BYTES = MAX_SIZE + 1024
_IDLE_WAIT_S = 0.05      # longest select() wait, so a stop request is seen promptly
_MAX_CATCH_UP_TICKS = 5  # further behind than this, the tick clock is re-anchored (counted)
_REMEMBERED_NONCES = 4096  # adapter nonces kept: a recorded HELLO older than this many sessions is not caught


class RobotEmulator:
    """The protocol's robot side around an :class:`EmulatedPlant`; see the module docstring.

    Use :meth:`bind` (or the context manager), then :meth:`serve` until ``should_stop()`` is true.
    """

    def __init__(self, config: EmulatorConfig, plant: EmulatedPlant, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.config = config
        self.plant = plant
        self._clock = clock_ns
        seed = config.faults.seed
        self.inbound = FaultyChannel(config.faults, config.step_s, random.Random(f"{seed}:in"))
        self.outbound = FaultyChannel(config.faults, config.step_s, random.Random(f"{seed}:out"))
        self._psk = keys.NO_KEY
        self._hello_key = keys.hello_key(keys.NO_KEY)
        self._sock: socket.socket | None = None
        self._session: Session | None = None
        self._queue: list[tuple[int, int, str, bytes, tuple]] = []  # (time, order, direction, data, address)
        self._order = itertools.count()
        self._next_tick_ns = 0
        self._nonces: collections.deque[bytes] = collections.deque(maxlen=_REMEMBERED_NONCES)
        self._nonce_set: set[bytes] = set()
        self._v1_logged: set[tuple] = set()
        self._stall_index = MOTOR_NAMES.index(config.stall_motor) if config.stall_motor else None
        self._stall_theta: float | None = None
        self._bound_address: tuple[str, int] | None = None
        #: Drops by DropReason value, plus ticks, states_sent, commands_applied, missed_commands,
        #: plan_points_followed, braking_ticks, foreign_applied, sessions, hello_refused,
        #: tick_overruns, plant_errors, received, send_errors, recv_errors, tapped.
        self.counters: collections.Counter[str] = collections.Counter()
        self.stall_injected_tick: int | None = None
        self.stall_injected_applied_step: int | None = None
        #: The version-3 driver (None with protocol 2).
        self.driver: DriverV3 | None = DriverV3(self) if config.protocol == 3 else None

    @property
    def stall_index(self) -> int | None:
        """Index of the stalled motor, None without a stall."""
        return self._stall_index

    # --- lifecycle -----------------------------------------------------------------------------

    def bind(self) -> tuple[str, int]:
        """Check the key (none: loopback only), open the UDP socket; the bound (host, port).

        Raises HilConfigError without a key on a non-loopback address, HilError when the
        socket cannot be bound.
        """
        self._psk = keys.require_key_or_loopback(self.config.psk, local=self.config.host, remote=None,
                                                 who="emulator --key-file")
        if self.config.psk is None:
            log.warning("emulator on %s has no key file: unauthenticated, allowed because it listens on loopback "
                        "only", self.config.host)
        self._hello_key = keys.hello_key(self._psk)
        if self.driver is not None:
            self.driver.set_psk(self._psk)
        self._sock = self._open_socket((self.config.host, self.config.port))
        self._bound_address = self.address
        return self.address

    @staticmethod
    def _open_socket(where: tuple[str, int]) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(where)
        except OSError as exc:
            sock.close()
            raise HilError(f"cannot bind UDP {where[0]}:{where[1]}: {exc}") from exc
        sock.setblocking(False)
        return sock

    def close_socket_for_restart(self) -> None:
        """A simulated driver restart: the socket closes; what is on its way to or from it is lost."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.counters["lost_in_restart"] += len(self._queue)
        self._queue.clear()

    def reopen_socket_after_restart(self) -> None:
        """The restarted driver binds the same address again."""
        assert self._bound_address is not None
        self._sock = self._open_socket(self._bound_address)

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            if self._bound_address is not None:  # closed for a simulated restart: the address it comes back on
                return self._bound_address
            raise HilError("the emulator is not bound")
        return self._sock.getsockname()[:2]

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._bound_address = None

    def __enter__(self) -> "RobotEmulator":
        self.bind()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the loop ------------------------------------------------------------------------------

    def serve(self, should_stop: Callable[[], bool], *, every_s: float = 1.0,
              periodic: Callable[[], None] | None = None) -> None:
        """Receive, tick and send until ``should_stop()`` is true (checked at least every 50 ms);
        ``periodic()`` (e.g. writing the summary) runs every ``every_s`` seconds."""
        if self._sock is None:
            self.bind()
        next_periodic = self._clock() + int(every_s * 1e9)
        while not should_stop():
            now = self._clock()
            events = [self._queue[0][0]] if self._queue else []
            if self.driver is not None:
                event = self.driver.next_event_ns()
                if event is not None:
                    events.append(event)
            elif self._session is not None and self._session.open:
                events.append(self._next_tick_ns)
            self.pump(min([_IDLE_WAIT_S] + [(e - now) / 1e9 for e in events]))
            if periodic is not None and self._clock() >= next_periodic:
                next_periodic += int(every_s * 1e9)
                periodic()

    def pump(self, wait_s: float = 0.0) -> None:
        """One pass of the loop: wait up to ``wait_s`` for datagrams, receive them, deliver what
        the fault channels have made due, run the ticks that are due, send what is due."""
        if self._sock is None:
            if self._bound_address is None:
                raise HilError("the emulator is not bound")
            time.sleep(max(0.0, wait_s))  # closed for a simulated driver restart: the robot ticks on
        else:
            try:
                ready, _, _ = select.select([self._sock], [], [], max(0.0, wait_s))
            except InterruptedError:
                ready = []
            if ready:
                self._receive_all()
        self._release_due()
        self._tick_if_due()
        self._release_due()

    def _receive_all(self) -> None:
        assert self._sock is not None
        while True:
            try:
                data, address = self._sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # ICMP errors of earlier sends surface here on some systems
                self.counters["recv_errors"] += 1
                log.debug("emulator receive failed: %s", exc)
                return
            self.counters["received"] += 1
            for t in self.inbound.schedule(self._clock()):
                heapq.heappush(self._queue, (t, next(self._order), "in", data, tuple(address[:2])))

    def now_ns(self) -> int:
        """The emulator's clock, ns."""
        return self._clock()

    def enqueue_out(self, data: bytes, address: tuple[str, int]) -> None:
        """Send ``data`` to ``address`` through the outbound fault channel."""
        for t in self.outbound.schedule(self._clock()):
            heapq.heappush(self._queue, (t, next(self._order), "out", data, address))

    def stall_injected(self, *, tick: int, applied_step: int, theta: float) -> None:
        """The version-3 driver froze the stalled motor: recorded as for version 2."""
        self.stall_injected_tick, self.stall_injected_applied_step = tick, applied_step
        log.warning("stall injected: motor %s frozen at %.6g rad from tick %d", self.config.stall_motor, theta, tick)

    def note_version_1(self, exc: ProtocolError, address: tuple) -> None:
        """One log line per peer address that speaks version 1."""
        if exc.reason == DropReason.VERSION_1 and address not in self._v1_logged:
            self._v1_logged.add(address)
            log.error("peer at %s:%d speaks HIL protocol v1; this side speaks v%d (authenticated plan "
                      "streaming): update the adapter (rebuild HilAdapter.fmu)", *address, self.config.protocol)

    def _release_due(self) -> None:
        now = self._clock()
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data, address = heapq.heappop(self._queue)
            if direction == "in":
                if self._sock is None:  # closed for a simulated restart meanwhile: lost
                    continue
                self.handle(data, address)
                if self.config.tap_port is not None:  # after handling: a sniffer sees what the robot got
                    self._sendto(data, ("127.0.0.1", self.config.tap_port), counter="tapped")
            else:
                self._sendto(data, address)

    def _send(self, session: Session, kind: Kind, payload, flags: Flag = Flag.NONE,
              key: bytes | None = None) -> None:
        session.out_seq += 1
        header = Header(kind=kind, session=session.session, seq=session.out_seq, stamp_ns=self._clock(), flags=flags)
        data = encode(header, payload, session.key if key is None else key)
        for t in self.outbound.schedule(self._clock()):
            heapq.heappush(self._queue, (t, next(self._order), "out", data, session.peer))

    def _sendto(self, data: bytes, address: tuple, counter: str = "datagrams_sent") -> None:
        if self._sock is None:  # closed for a simulated driver restart
            self.counters["lost_in_restart"] += 1
            return
        try:
            self._sock.sendto(data, address)
            self.counters[counter] += 1
        except OSError as exc:
            self.counters["send_errors"] += 1
            log.debug("emulator send failed: %s", exc)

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
        address = tuple(address[:2])
        if self.driver is not None:
            self.driver.handle(data, address)
            return
        try:
            message = decode(data, self._key_for, accept=(Kind.HELLO, Kind.COMMAND, Kind.BYE))
        except ProtocolError as exc:
            self._drop(exc.reason)
            self.note_version_1(exc, address)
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
            reading = self.plant.start(hello)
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

    def _tick_if_due(self) -> None:
        if self.driver is not None:
            self.driver.tick_if_due()
            return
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
            self.stall_injected_tick = s.tick + 1  # the first STATE tick measured with the motor frozen
            self.stall_injected_applied_step = s.applied_step
            log.warning("stall injected: motor %s frozen at %.6g rad from tick %d (session time %.3f s)",
                        self.config.stall_motor, self._stall_theta, s.tick + 1, s.tick * self.config.step_s)
        theta = theta[:i] + (self._stall_theta,) + theta[i + 1:]
        vel = vel[:i] + (0.0,) + vel[i + 1:]
        return theta, vel

    def _tick(self, s: Session) -> None:
        advance(s, self.counters, self.config.step_s)
        theta, vel = self._servo_target(s)
        try:
            s.reading = self.plant.step(theta, vel)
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

    # --- counters ------------------------------------------------------------------------------

    @property
    def auth_dropped(self) -> int:
        """Datagrams dropped because they could not be authenticated as new (forged, replayed, other key)."""
        return emulator_summary.auth_dropped(self.counters)

    def summary_dict(self) -> dict[str, Any]:
        """Every counter, as the soak reads them (``docs/hil-protocol.md``, "Emulator")."""
        return emulator_summary.summary_dict(self.counters, self.inbound.counts, self.outbound.counts,
                                             stall_injected_tick=self.stall_injected_tick,
                                             stall_injected_applied_step=self.stall_injected_applied_step,
                                             protocol=self.config.protocol, tick_ms=self.config.tick_ms)

    def write_summary(self, path: Path) -> None:
        """Write :meth:`summary_dict` as JSON to ``path`` atomically (a reader never sees half a file)."""
        emulator_summary.write_summary(self.summary_dict(), path)

    def summary(self) -> str:
        """One line of counters (the CLI prints it at the end)."""
        return emulator_summary.summary_line(self.summary_dict())
