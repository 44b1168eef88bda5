"""The robot emulator: the simulated plant behind the HIL protocol v2, ticking on the wall clock.

``python -m cosim emulate`` runs :class:`RobotEmulator` with :class:`FmuPlant`
(``MicroIgesPlant.fmu`` through fmpy). It behaves as ``docs/hil-protocol.md`` asks of a robot
driver:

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
import json
import logging
import math
import os
import random
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

from cosim.hil import keys
from cosim.hil.errors import HilConfigError, HilError, PlantError
from cosim.hil.protocol import (AUTH_REASONS, MAX_SIZE, Command, DropReason, Flag, Header, Hello, Kind, Message,
                                ProtocolError, State, Welcome, brake_step, decode, encode)
from cosim.hil.spec import DEFAULT_PORT
from plant_models.params import MOTOR_NAMES

log = logging.getLogger(__name__)

__all__ = ["EmulatedPlant", "EmulatorConfig", "EmulatorConfigError", "FaultConfig", "FaultyChannel", "FmuPlant",
           "PlantError", "PlantReading", "RobotEmulator"]

_RECV_BYTES = MAX_SIZE + 1024
_IDLE_WAIT_S = 0.05      # longest select() wait, so a stop request is seen promptly
_MAX_CATCH_UP_TICKS = 5  # further behind than this, the tick clock is re-anchored (counted)
_REORDER_HOLD_STEPS = 1.5
_DUPLICATE_GAP_S = 0.001
_REMEMBERED_NONCES = 4096  # adapter nonces kept: a recorded HELLO older than this many sessions is not caught


class EmulatorConfigError(HilConfigError):
    """An emulator or fault setting is invalid; the message names it, its value and the expectation."""


def _fraction(name: str, value: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
        raise EmulatorConfigError(f"{name}: expected a fraction in [0, 1], got {value!r}")


def _seconds(name: str, value: float, top: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                       and 0.0 <= value <= top):
        raise EmulatorConfigError(f"{name}: expected 0..{top:g} s, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    """Faults injected on every datagram, each direction independently.

    Attributes:
        loss: probability that a datagram is lost (independently of the others).
        burst_loss: long-run fraction of datagrams lost in bursts of ``burst_len`` consecutive ones.
        burst_len: (min, max) datagrams per burst, each burst's length uniform in that range.
        delay_s: one-way delay added to every datagram, s.
        jitter_s: each datagram's delay is uniform in [delay_s - jitter_s, delay_s + jitter_s],
            clipped at 0 (datagrams may then overtake each other).
        reorder: probability that a datagram is held back 1.5 steps (the next overtakes it).
        duplicate: probability that a datagram is delivered twice (1 ms apart).
        seed: seed of the fault draws (the same seed and traffic give the same faults).
    """

    loss: float = 0.0
    burst_loss: float = 0.0
    burst_len: tuple[int, int] = (3, 5)
    delay_s: float = 0.0
    jitter_s: float = 0.0
    reorder: float = 0.0
    duplicate: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "burst_loss", "reorder", "duplicate"):
            _fraction(name, getattr(self, name))
        _seconds("delay_s", self.delay_s, 10.0)
        _seconds("jitter_s", self.jitter_s, 10.0)
        lo_hi = self.burst_len
        if not (isinstance(lo_hi, tuple) and len(lo_hi) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) for v in lo_hi) and 1 <= lo_hi[0] <= lo_hi[1]):
            raise EmulatorConfigError(f"burst_len: expected (MIN, MAX) integers with 1 <= MIN <= MAX, got {lo_hi!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise EmulatorConfigError(f"seed: expected an integer, got {self.seed!r}")
        top = self.mean_burst_len / (self.mean_burst_len + 1.0)  # bursts separated by one datagram at least
        if self.burst_loss > top:
            raise EmulatorConfigError(f"burst_loss: expected at most {top:.3g} with bursts of {lo_hi[0]}..{lo_hi[1]} "
                                      f"(one datagram passes between bursts), got {self.burst_loss!r}")

    @property
    def mean_burst_len(self) -> float:
        return (self.burst_len[0] + self.burst_len[1]) / 2.0


@dataclass(frozen=True, kw_only=True)
class EmulatorConfig:
    """Where the emulator listens, how it ticks, its key and its injected faults.

    Attributes:
        host: the address to bind (loopback by default).
        port: UDP port; 0 picks a free one (read it back from :attr:`RobotEmulator.address`).
        step_s: the tick, s (the plant's fixed step).
        hold_after_s: no command for this long sets HOLDING on the states.
        faults: the injected link faults.
        psk: the pre-shared key (:func:`cosim.hil.keys.load_key`); None: no key, allowed only
            when bound to a loopback address (checked at :meth:`RobotEmulator.bind`).
        stall_motor: a motor name (R, e1, e2, W, j1) whose servo target is frozen where the motor
            is from ``stall_at_s`` of session time on; None: no stall.
        stall_at_s: when the stall starts, s after the session opened.
        tap_port: every datagram delivered to the robot is also sent to 127.0.0.1:tap_port.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    step_s: float = 0.01
    hold_after_s: float = 0.1
    faults: FaultConfig = field(default_factory=FaultConfig)
    psk: bytes | None = None
    stall_motor: str | None = None
    stall_at_s: float | None = None
    tap_port: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise EmulatorConfigError(f"port: expected an integer 0..65535 (0 = any free port), got {self.port!r}")
        for name in ("step_s", "hold_after_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise EmulatorConfigError(f"{name}: expected a positive number of seconds, got {value!r}")
        if (self.stall_motor is None) != (self.stall_at_s is None):
            raise EmulatorConfigError(f"stall_motor, stall_at_s: expected both or neither, got "
                                      f"{self.stall_motor!r} and {self.stall_at_s!r}")
        if self.stall_motor is not None and self.stall_motor not in MOTOR_NAMES:
            raise EmulatorConfigError(f"stall_motor: expected one of {list(MOTOR_NAMES)}, got {self.stall_motor!r}")
        if self.stall_at_s is not None:
            _seconds("stall_at_s", self.stall_at_s, 1e6)
        if self.tap_port is not None and (isinstance(self.tap_port, bool) or not isinstance(self.tap_port, int)
                                          or not 1 <= self.tap_port <= 65535):
            raise EmulatorConfigError(f"tap_port: expected an integer 1..65535, got {self.tap_port!r}")
        if self.psk is not None and not (isinstance(self.psk, bytes) and len(self.psk) >= 16):
            raise EmulatorConfigError(f"psk: expected at least 16 bytes or None, got {type(self.psk).__name__}")

    def __repr__(self) -> str:  # never print the key
        return (f"EmulatorConfig(host={self.host!r}, port={self.port}, key={'yes' if self.psk else 'none'}, "
                f"faults={self.faults!r}, stall_motor={self.stall_motor!r}, stall_at_s={self.stall_at_s!r}, "
                f"tap_port={self.tap_port!r})")


@dataclass(frozen=True, kw_only=True)
class PlantReading:
    """One measurement: theta (5, rad), theta_dot (5, rad/s), tau (6, mN.m), q (8, rad), tip (3, m)
    and the plant's command counters. ``truth``: q and tip are true values."""

    theta_rad: tuple[float, ...]
    theta_dot_rad_s: tuple[float, ...]
    tau_mnm: tuple[float, ...]
    q_rad: tuple[float, ...]
    tip_m: tuple[float, ...]
    rejected: int = 0
    clamped: int = 0
    truth: bool = True


class EmulatedPlant(Protocol):
    """What the emulator drives: restart with a HELLO's parameters, step one tick with a servo
    target (theta_cmd (5, rad): the position for the end of the tick; theta_dot_cmd (5, rad/s))."""

    def start(self, hello: Hello) -> PlantReading: ...

    def step(self, theta_cmd_rad: Sequence[float], theta_dot_cmd_rad_s: Sequence[float]) -> PlantReading: ...

    def close(self) -> None: ...


class FaultyChannel:
    """Decides when (and whether, and how often) each datagram of one direction is delivered.

    Draws per datagram, in this order, from its own seeded generator: burst (a burst in progress
    loses the datagram; the datagram right after a burst passes, so bursts never merge; else one
    draw starts a new burst with the probability that gives the long-run ``burst_loss`` fraction,
    and one more its length), loss, jitter, reorder, duplicate.
    """

    def __init__(self, faults: FaultConfig, step_s: float, rng: random.Random) -> None:
        self.faults, self.rng = faults, rng
        self._reorder_ns = int(_REORDER_HOLD_STEPS * step_s * 1e9)
        self._burst_left = 0
        self._after_burst = False
        # After a burst of mean length L, one datagram passes, then each starts a burst with
        # probability p: 1/p good ones per burst, a lost share L / (L + 1/p); solved for p.
        f, mean = faults.burst_loss, faults.mean_burst_len
        self._burst_start = f / (mean * (1.0 - f)) if f > 0 else 0.0
        self.counts: collections.Counter[str] = collections.Counter()

    def schedule(self, now_ns: int) -> list[int]:
        """Delivery times (ns) of one datagram offered at ``now_ns``: [] lost, two duplicated."""
        f, rng = self.faults, self.rng
        if self._burst_left > 0:
            self._burst_left -= 1
            self.counts["lost"] += 1
            self.counts["burst_lost"] += 1
            self._after_burst = self._burst_left == 0
            return []
        if self._after_burst:  # one datagram between bursts, so no two merge into a longer one
            self._after_burst = False
        elif self._burst_start and rng.random() < self._burst_start:
            self._burst_left = rng.randint(*f.burst_len) - 1
            self.counts["lost"] += 1
            self.counts["burst_lost"] += 1
            self.counts["bursts"] += 1
            return []
        if f.loss and rng.random() < f.loss:
            self.counts["lost"] += 1
            return []
        delay_s = f.delay_s
        if f.jitter_s:
            delay_s = max(0.0, delay_s + rng.uniform(-f.jitter_s, f.jitter_s))
        t = now_ns + int(delay_s * 1e9)
        if f.reorder and rng.random() < f.reorder:
            t += self._reorder_ns
            self.counts["reordered"] += 1
        times = [t]
        if f.duplicate and rng.random() < f.duplicate:
            times.append(t + int(_DUPLICATE_GAP_S * 1e9))
            self.counts["duplicated"] += 1
        return times


@dataclass
class _Session:
    session: int
    peer: tuple[str, int]
    nonce_a: bytes
    nonce_r: bytes
    key: bytes
    opened_ns: int
    reading: PlantReading
    target_rad: tuple[float, ...]
    target_vel: tuple[float, ...]
    tick: int = 0
    newest_rx_seq: int = 0         # newest COMMAND/BYE seq received (duplicates and older ones are dropped)
    newest_step: int = -1          # cmd_step of the newest command received (HOLD included)
    cmd_seq: int = 0               # seq and stamp of the newest command applied (the echo)
    cmd_stamp_ns: int = 0
    pending: Command | None = None
    pending_hold: bool = False
    pending_seq: int = 0
    pending_stamp_ns: int = 0
    pending_foreign: bool = False
    plan: Command | None = None    # the plan being followed; None: hold
    point: int = 0                 # the index applied at the last tick (>= n_points: braking)
    applied_step: int = -1
    last_cmd_ns: int = 0
    out_seq: int = 0
    open: bool = True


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
        self._session: _Session | None = None
        self._queue: list[tuple[int, int, str, bytes, tuple]] = []  # (time, order, direction, data, address)
        self._order = itertools.count()
        self._next_tick_ns = 0
        self._nonces: collections.deque[bytes] = collections.deque(maxlen=_REMEMBERED_NONCES)
        self._nonce_set: set[bytes] = set()
        self._v1_logged: set[tuple] = set()
        self._stall_index = MOTOR_NAMES.index(config.stall_motor) if config.stall_motor else None
        self._stall_theta: float | None = None
        #: Drops by DropReason value, plus ticks, states_sent, commands_applied, missed_commands,
        #: plan_points_followed, braking_ticks, foreign_applied, sessions, hello_refused,
        #: tick_overruns, plant_errors, received, send_errors, recv_errors, tapped.
        self.counters: collections.Counter[str] = collections.Counter()
        self.stall_injected_tick: int | None = None
        self.stall_injected_applied_step: int | None = None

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
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.config.host, self.config.port))
        except OSError as exc:
            sock.close()
            raise HilError(f"cannot bind UDP {self.config.host}:{self.config.port}: {exc}") from exc
        sock.setblocking(False)
        self._sock = sock
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise HilError("the emulator is not bound")
        return self._sock.getsockname()[:2]

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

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
            if self._session is not None and self._session.open:
                events.append(self._next_tick_ns)
            self.pump(min([_IDLE_WAIT_S] + [(e - now) / 1e9 for e in events]))
            if periodic is not None and self._clock() >= next_periodic:
                next_periodic += int(every_s * 1e9)
                periodic()

    def pump(self, wait_s: float = 0.0) -> None:
        """One pass of the loop: wait up to ``wait_s`` for datagrams, receive them, deliver what
        the fault channels have made due, run the ticks that are due, send what is due."""
        if self._sock is None:
            raise HilError("the emulator is not bound")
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

    def _release_due(self) -> None:
        now = self._clock()
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data, address = heapq.heappop(self._queue)
            if direction == "in":
                self.handle(data, address)
                if self.config.tap_port is not None:  # after handling: a sniffer sees what the robot got
                    self._sendto(data, ("127.0.0.1", self.config.tap_port), counter="tapped")
            else:
                self._sendto(data, address)

    def _send(self, session: _Session, kind: Kind, payload, flags: Flag = Flag.NONE,
              key: bytes | None = None) -> None:
        session.out_seq += 1
        header = Header(kind=kind, session=session.session, seq=session.out_seq, stamp_ns=self._clock(), flags=flags)
        data = encode(header, payload, session.key if key is None else key)
        for t in self.outbound.schedule(self._clock()):
            heapq.heappush(self._queue, (t, next(self._order), "out", data, session.peer))

    def _sendto(self, data: bytes, address: tuple, counter: str = "datagrams_sent") -> None:
        assert self._sock is not None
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
        try:
            message = decode(data, self._key_for, accept=(Kind.HELLO, Kind.COMMAND, Kind.BYE))
        except ProtocolError as exc:
            self._drop(exc.reason)
            if exc.reason == DropReason.VERSION_1 and address not in self._v1_logged:
                self._v1_logged.add(address)
                log.error("peer at %s:%d speaks HIL protocol v1; this side speaks v2 (authenticated plan "
                          "streaming): update the adapter (rebuild HilAdapter.fmu)", *address)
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
        s = _Session(session=message.header.session, peer=peer, nonce_a=hello.nonce, nonce_r=nonce_r,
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

    def _advance(self, s: _Session) -> None:
        """Choose this tick's target: a newer plan's point for this tick, the next point, braking, or hold.

        A newer plan is entered at the point of its own that belongs to this tick on the plan
        clock: the tick after the point last applied (applied_step + point + 1), counted from the
        new plan's cmd_step. Normally that is point 0; a plan that arrives after the robot has run
        ahead along the old one (a late datagram, a stalled master) is entered further on, so the
        robot never steps back along the path."""
        zeros = (0.0,) * len(s.target_rad)
        if s.pending is not None:
            command, hold = s.pending, s.pending_hold
            s.cmd_seq, s.cmd_stamp_ns = s.pending_seq, s.pending_stamp_ns
            s.pending = None
            if hold:  # hold the last target, forget the plan; the echo keeps the point last applied
                s.plan, s.target_vel = None, zeros
                return
            following = s.plan is not None
            entry = max(0, s.applied_step + s.point + 1 - command.cmd_step) if following else 0
            s.plan, s.point, s.applied_step = command, entry, command.cmd_step
            if entry < len(command.points):
                p = command.points[entry]
                s.target_rad, s.target_vel = p.theta_rad, p.theta_dot_rad_s
            else:  # the whole plan lies behind the robot's clock: brake on from where it is
                s.target_rad, s.target_vel = brake_step(s.target_rad, s.target_vel, command.brake_decel,
                                                        self.config.step_s)
                self.counters["braking_ticks"] += 1
            if entry:
                self.counters["plans_entered_late"] += 1
            self.counters["commands_applied"] += 1
            if s.pending_foreign:
                self.counters["foreign_applied"] += 1
            return
        self.counters["missed_commands"] += 1
        if s.plan is None:  # before the first command, or after HOLD: hold
            s.target_vel = zeros
            return
        s.point += 1
        if s.point < len(s.plan.points):
            p = s.plan.points[s.point]
            s.target_rad, s.target_vel = p.theta_rad, p.theta_dot_rad_s
            self.counters["plan_points_followed"] += 1
        else:
            s.target_rad, s.target_vel = brake_step(s.target_rad, s.target_vel, s.plan.brake_decel,
                                                    self.config.step_s)
            self.counters["braking_ticks"] += 1

    def _servo_target(self, s: _Session) -> tuple[tuple[float, ...], tuple[float, ...]]:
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

    def _tick(self, s: _Session) -> None:
        self._advance(s)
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

    def _send_state(self, s: _Session) -> None:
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
        return sum(self.counters[r.value] for r in AUTH_REASONS)

    def summary_dict(self) -> dict[str, Any]:
        """Every counter, as the soak reads them (``docs/hil-protocol.md``, "Emulator")."""
        c = self.counters
        out: dict[str, Any] = {name: c[name] for name in (
            "ticks", "commands_applied", "missed_commands", "plan_points_followed", "braking_ticks",
            "foreign_applied", "sessions")}
        out["auth_dropped"] = self.auth_dropped
        out["v1_datagrams"] = c[DropReason.VERSION_1.value]
        out["stall_injected_tick"] = self.stall_injected_tick
        out["stall_injected_applied_step"] = self.stall_injected_applied_step
        out["dropped"] = {r.value: c[r.value] for r in DropReason if c[r.value]}
        out["faults"] = {f"in_{k}": v for k, v in sorted(self.inbound.counts.items())}
        out["faults"].update({f"out_{k}": v for k, v in sorted(self.outbound.counts.items())})
        reasons = {r.value for r in DropReason}
        out["other"] = {k: v for k, v in sorted(c.items()) if k not in reasons and k not in out}
        return out

    def write_summary(self, path: Path) -> None:
        """Write :meth:`summary_dict` as JSON to ``path`` atomically (a reader never sees half a file)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.summary_dict(), indent=1, sort_keys=True) + "\n")
        os.replace(tmp, path)

    def summary(self) -> str:
        """One line of counters (the CLI prints it at the end)."""
        d = self.summary_dict()
        flat = {k: v for k, v in d.items() if not isinstance(v, dict)}
        for group in ("dropped", "faults", "other"):
            flat.update(d[group])
        return ", ".join(f"{k}={v}" for k, v in sorted(flat.items()))


# --- the plant FMU through fmpy ------------------------------------------------------------------

class FmuPlant:
    """``MicroIgesPlant.fmu`` (or any FMU with the plant's variables) as an :class:`EmulatedPlant`.

    The instance is created at the first :meth:`start` and reset at each later one. It is
    terminated but never freed: pythonfmu's free corrupts the interpreter (see cosim.core.master's docstring), and
    the CLI leaves with os._exit.
    """

    def __init__(self, fmu: Path, *, step_s: float = 0.01) -> None:
        from fmpy import extract, read_model_description

        fmu = Path(fmu)
        if not fmu.is_file():
            raise PlantError(f"plant FMU {fmu} does not exist (build it with 'python -m cosim build')")
        self.step_s = step_s
        self._md = read_model_description(str(fmu))
        self._unzip = extract(str(fmu))
        self._vr = {v.name: v.valueReference for v in self._md.modelVariables}
        from plant_models import plant_spec

        self._spec = plant_spec
        missing = [n for n in plant_spec.VARIABLES if n.name not in self._vr]
        if missing:
            raise PlantError(f"{fmu}: not a plant FMU, it lacks {[v.name for v in missing][:5]}")
        self._in = [self._vr[n] for n in plant_spec.THETA_CMD_NAMES + plant_spec.THETA_DOT_CMD_NAMES]
        self._out = [self._vr[n] for n in plant_spec.REAL_OUTPUT_NAMES]
        self._counters = [self._vr[n] for n in plant_spec.COUNTER_NAMES]
        self._fmu = None
        self._k = 0
        self._messages: collections.deque[str] = collections.deque(maxlen=50)
        self._callbacks = None
        self._state = "none"

    def _make_callbacks(self):
        from fmpy import calloc, free
        from fmpy import fmi2

        cb = fmi2.fmi2CallbackFunctions()
        cb.logger = fmi2.fmi2CallbackLoggerTYPE(self._on_log)
        cb.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(free)
        return cb

    def _on_log(self, _env, _instance, status, _category, message) -> None:
        text = (message or b"").decode("utf-8", "replace")
        self._messages.append(text)
        log.log(logging.WARNING if status >= 1 else logging.DEBUG, "plant FMU: %s", text)

    def start(self, hello: Hello) -> PlantReading:
        from fmpy.fmi1 import FMICallException
        from fmpy.fmi2 import FMU2Slave

        from plant_models.params import MOTOR_NAMES
        from plant_models.plant_params import PlantConfigError

        values = {"noise_seed": hello.noise_seed, "tau_noise_scale": hello.tau_noise_scale,
                  "friction_scale": hello.friction_scale, "backlash_scale": hello.backlash_scale,
                  "stiffness_scale": hello.stiffness_scale}
        values.update({f"theta0_{m}": v for m, v in zip(MOTOR_NAMES, hello.theta0_rad)})
        try:
            self._spec.plant_from_parameters(values)  # refuse before the FMU would
        except PlantConfigError as exc:
            raise PlantError(f"invalid HELLO parameter: {exc}") from exc
        try:
            if self._fmu is None:
                self._callbacks = self._make_callbacks()
                self._fmu = FMU2Slave(guid=self._md.guid, unzipDirectory=self._unzip,
                                      modelIdentifier=self._md.coSimulation.modelIdentifier, instanceName="robot")
                self._fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
            elif self._state == "initialized":
                self._fmu.reset()
            fmu = self._fmu
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.setInteger([self._vr["noise_seed"]], [int(hello.noise_seed)])
            names = [n for n in values if n != "noise_seed"]
            fmu.setReal([self._vr[n] for n in names], [float(values[n]) for n in names])
            fmu.setReal(self._in, list(hello.theta0_rad) + [0.0] * len(hello.theta0_rad))
            fmu.exitInitializationMode()
        except FMICallException as exc:
            self._state = "failed"
            raise PlantError(f"plant FMU refused to start: {exc}; log: {list(self._messages)}") from exc
        self._state = "initialized"
        self._k = 0
        return self._read()

    def step(self, theta_cmd_rad: Sequence[float], theta_dot_cmd_rad_s: Sequence[float]) -> PlantReading:
        from fmpy.fmi1 import FMICallException

        if self._fmu is None or self._state != "initialized":
            raise PlantError("step before start")
        try:
            self._fmu.setReal(self._in, list(theta_cmd_rad) + list(theta_dot_cmd_rad_s))
            self._fmu.doStep(currentCommunicationPoint=self._k * self.step_s, communicationStepSize=self.step_s)
        except FMICallException as exc:
            self._state = "failed"
            raise PlantError(f"plant FMU step {self._k} failed: {exc}; log: {list(self._messages)}") from exc
        self._k += 1
        return self._read()

    def _read(self) -> PlantReading:
        assert self._fmu is not None
        v = self._fmu.getReal(self._out)
        rejected, clamped = self._fmu.getInteger(self._counters)
        return PlantReading(theta_rad=tuple(v[0:5]), theta_dot_rad_s=tuple(v[5:10]), tau_mnm=tuple(v[10:16]),
                            q_rad=tuple(v[16:24]), tip_m=tuple(v[24:27]), rejected=rejected, clamped=clamped)

    def close(self) -> None:
        """Terminate the instance (never freed, see the class docstring) and remove the unzipped files."""
        import shutil

        if self._fmu is not None and self._state == "initialized":
            self._fmu.terminate()
            self._state = "terminated"
        shutil.rmtree(self._unzip, ignore_errors=True)
