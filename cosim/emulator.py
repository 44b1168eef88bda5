"""The robot emulator: the simulated plant behind the HIL protocol, ticking on the wall clock.

``python -m cosim emulate`` runs :class:`RobotEmulator` with :class:`FmuPlant`
(``MicroIgesPlant.fmu`` through fmpy). It behaves as the protocol document asks of a robot
driver (``docs/hil-protocol.md``):

- A HELLO opens a session (the latest HELLO wins): the plant restarts with the HELLO's
  parameters, the emulator answers at once with a STATE (tick 0), then ticks every ``step_s``
  on absolute deadlines t_open + j·step_s (``time.monotonic_ns``).
- Each tick applies the newest COMMAND received since the last tick (datagrams of another
  address or session, malformed, duplicate or older ones are dropped and counted), steps the
  plant one step and sends one STATE echoing the command's sequence number and stamp.
- A tick without a new command holds the last commanded position with zero velocity
  feed-forward: the robot never moves past a position it was sent. After ``hold_after_s``
  without any command the STATE carries HOLDING. A HOLD command, a BYE (the session ends), or
  no session at all: the same hold.

Fault injection (:class:`FaultConfig`, seeded) acts on every datagram in both directions:
loss, a fixed one-way delay, reordering (a datagram held back by 1.5 steps so the next one
overtakes it) and duplication.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, Sequence

from cosim.errors import ConfigError, CosimError
from cosim.hil_protocol import (Bye, Command, DropReason, Flag, Header, Hello, Kind, Message, ProtocolError, State,
                                decode, encode)
from cosim.hil_spec import DEFAULT_PORT

log = logging.getLogger(__name__)

_RECV_BYTES = 2048
_IDLE_WAIT_S = 0.05      # longest select() wait, so a stop request is seen promptly
_MAX_CATCH_UP_TICKS = 5  # further behind than this, the tick clock is re-anchored (counted)
_REORDER_HOLD_STEPS = 1.5
_DUPLICATE_GAP_S = 0.001


class EmulatorConfigError(ConfigError):
    """An emulator or fault setting is invalid; the message names it, its value and the expectation."""


class PlantError(CosimError):
    """The plant could not be (re)started with a HELLO's parameters, or a step failed."""


def _fraction(name: str, value: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
        raise EmulatorConfigError(f"{name}: expected a fraction in [0, 1], got {value!r}")


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    """Faults injected on every datagram, each direction independently.

    Attributes:
        loss: probability that a datagram is lost.
        delay_s: one-way delay added to every datagram, s.
        reorder: probability that a datagram is held back 1.5 steps (the next overtakes it).
        duplicate: probability that a datagram is delivered twice (1 ms apart).
        seed: seed of the fault draws.
    """

    loss: float = 0.0
    delay_s: float = 0.0
    reorder: float = 0.0
    duplicate: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "reorder", "duplicate"):
            _fraction(name, getattr(self, name))
        if isinstance(self.delay_s, bool) or not (isinstance(self.delay_s, (int, float))
                                                  and math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 10.0):
            raise EmulatorConfigError(f"delay_s: expected 0..10 s, got {self.delay_s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise EmulatorConfigError(f"seed: expected an integer, got {self.seed!r}")


@dataclass(frozen=True, kw_only=True)
class EmulatorConfig:
    """Where the emulator listens and how it ticks.

    Attributes:
        host: the address to bind (loopback by default).
        port: UDP port; 0 picks a free one (read it back from :attr:`RobotEmulator.address`).
        step_s: the tick, s (the plant's fixed step).
        hold_after_s: no command for this long sets HOLDING on the states.
        faults: the injected faults.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    step_s: float = 0.01
    hold_after_s: float = 0.1
    faults: FaultConfig = field(default_factory=FaultConfig)

    def __post_init__(self) -> None:
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise EmulatorConfigError(f"port: expected an integer 0..65535 (0 = any free port), got {self.port!r}")
        for name in ("step_s", "hold_after_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise EmulatorConfigError(f"{name}: expected a positive number of seconds, got {value!r}")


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
    """What the emulator drives: restart with a HELLO's parameters, step 10 ms with a command."""

    def start(self, hello: Hello) -> PlantReading: ...

    def step(self, theta_cmd_rad: Sequence[float], theta_dot_cmd_rad_s: Sequence[float]) -> PlantReading: ...

    def close(self) -> None: ...


class FaultyChannel:
    """Decides when (and whether, and how often) each datagram of one direction is delivered."""

    def __init__(self, faults: FaultConfig, step_s: float, rng: random.Random) -> None:
        self.faults, self.rng = faults, rng
        self._delay_ns = int(faults.delay_s * 1e9)
        self._reorder_ns = int(_REORDER_HOLD_STEPS * step_s * 1e9)
        self.counts: collections.Counter[str] = collections.Counter()

    def schedule(self, now_ns: int) -> list[int]:
        """Delivery times (ns) of one datagram offered at ``now_ns``: [] lost, two duplicated."""
        f, rng = self.faults, self.rng
        if f.loss and rng.random() < f.loss:
            self.counts["lost"] += 1
            return []
        t = now_ns + self._delay_ns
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
    opened_ns: int
    tick: int = 0
    newest_cmd_seq: int = 0
    newest_cmd_stamp_ns: int = 0
    pending: Command | None = None
    pending_hold: bool = False
    target_rad: tuple[float, ...] = ()
    last_cmd_ns: int = 0
    reading: PlantReading | None = None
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
        rng = random.Random(config.faults.seed)
        self.inbound = FaultyChannel(config.faults, config.step_s, rng)
        self.outbound = FaultyChannel(config.faults, config.step_s, rng)
        self._sock: socket.socket | None = None
        self._session: _Session | None = None
        self._queue: list[tuple[int, int, str, bytes, tuple]] = []  # (time, order, direction, data, address)
        self._order = itertools.count()
        self._next_tick_ns = 0
        #: Drops by DropReason value, plus ticks, states_sent, commands_applied, missed_commands,
        #: sessions, hello_refused, tick_overruns.
        self.counters: collections.Counter[str] = collections.Counter()

    # --- lifecycle -----------------------------------------------------------------------------

    def bind(self) -> tuple[str, int]:
        """Open the UDP socket; the bound (host, port)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.config.host, self.config.port))
        except OSError as exc:
            sock.close()
            raise CosimError(f"cannot bind UDP {self.config.host}:{self.config.port}: {exc}") from exc
        sock.setblocking(False)
        self._sock = sock
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise CosimError("the emulator is not bound")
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

    def serve(self, should_stop: Callable[[], bool]) -> None:
        """Receive, tick and send until ``should_stop()`` is true (checked at least every 50 ms)."""
        if self._sock is None:
            self.bind()
        while not should_stop():
            now = self._clock()
            events = [self._queue[0][0]] if self._queue else []
            if self._session is not None and self._session.open:
                events.append(self._next_tick_ns)
            wait_s = min([_IDLE_WAIT_S] + [(e - now) / 1e9 for e in events])
            try:
                ready, _, _ = select.select([self._sock], [], [], max(0.0, wait_s))
            except InterruptedError:
                continue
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
                heapq.heappush(self._queue, (t, next(self._order), "in", data, address))

    def _release_due(self) -> None:
        now = self._clock()
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data, address = heapq.heappop(self._queue)
            if direction == "in":
                self._handle(data, address)
            else:
                self._sendto(data, address)

    def _send(self, session: _Session, data_for: Callable[[int], bytes]) -> None:
        session.out_seq += 1
        data = data_for(session.out_seq)
        for t in self.outbound.schedule(self._clock()):
            heapq.heappush(self._queue, (t, next(self._order), "out", data, session.peer))

    def _sendto(self, data: bytes, address: tuple) -> None:
        assert self._sock is not None
        try:
            self._sock.sendto(data, address)
            self.counters["states_sent"] += 1
        except OSError as exc:
            self.counters["send_errors"] += 1
            log.debug("emulator send failed: %s", exc)

    # --- messages ------------------------------------------------------------------------------

    def _handle(self, data: bytes, address: tuple) -> None:
        try:
            message = decode(data, accept=(Kind.HELLO, Kind.COMMAND, Kind.BYE))
        except ProtocolError as exc:
            self.counters[exc.reason.value] += 1
            return
        kind = message.header.kind
        if kind == Kind.HELLO:
            self._hello(message, tuple(address[:2]))
            return
        s = self._session
        if s is None or tuple(address[:2]) != s.peer:
            self.counters[DropReason.FOREIGN_ADDRESS.value] += 1
            return
        if message.header.session != s.session:
            self.counters[DropReason.WRONG_SESSION.value] += 1
            return
        if kind == Kind.BYE:
            s.open = False
            log.info("session %08x closed by BYE", s.session)
            return
        seq = message.header.seq
        if seq <= s.newest_cmd_seq:
            self.counters[(DropReason.DUPLICATE if seq == s.newest_cmd_seq else DropReason.LATE).value] += 1
            return
        s.newest_cmd_seq, s.newest_cmd_stamp_ns = seq, message.header.stamp_ns
        s.pending = message.payload  # type: ignore[assignment]
        s.pending_hold = bool(message.header.flags & Flag.HOLD)
        s.last_cmd_ns = self._clock()

    def _hello(self, message: Message, peer: tuple[str, int]) -> None:
        hello: Hello = message.payload  # type: ignore[assignment]
        s = self._session
        if s is not None and s.session == message.header.session and s.peer == peer:
            if s.open and s.reading is not None:  # a repeated HELLO: answer again, do not restart
                self._send_state(s)
            return
        if not math.isclose(hello.step_s, self.config.step_s, rel_tol=1e-9):
            self.counters["hello_refused"] += 1
            log.error("HELLO from %s:%d refused: step_s %r, this robot ticks at %r s", *peer, hello.step_s,
                      self.config.step_s)
            return
        try:
            reading = self.plant.start(hello)
        except PlantError as exc:
            self.counters["hello_refused"] += 1
            log.error("HELLO from %s:%d refused: %s", *peer, exc)
            return
        now = self._clock()
        s = _Session(session=message.header.session, peer=peer, opened_ns=now, reading=reading,
                     target_rad=tuple(reading.theta_rad), last_cmd_ns=now)
        self._session = s
        self._next_tick_ns = now + int(self.config.step_s * 1e9)
        self.counters["sessions"] += 1
        log.info("session %08x opened by %s:%d", s.session, *peer)
        self._send_state(s)

    def _tick_if_due(self) -> None:
        s = self._session
        if s is None or not s.open:
            return
        step_ns = int(self.config.step_s * 1e9)
        now = self._clock()
        if now - self._next_tick_ns > _MAX_CATCH_UP_TICKS * step_ns:
            self.counters["tick_overruns"] += 1
            self._next_tick_ns = now
        while self._next_tick_ns <= now:
            self._tick(s)
            self._next_tick_ns += step_ns

    def _tick(self, s: _Session) -> None:
        zeros = (0.0,) * len(s.target_rad)
        if s.pending is not None and not s.pending_hold:
            s.target_rad = tuple(s.pending.theta_cmd_rad)
            velocity = tuple(s.pending.theta_dot_cmd_rad_s)
            self.counters["commands_applied"] += 1
        else:
            velocity = zeros  # no new command (or HOLD): hold the last commanded position
            if s.pending is None:
                self.counters["missed_commands"] += 1
        s.pending, s.pending_hold = None, False
        try:
            s.reading = self.plant.step(s.target_rad, velocity)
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
        assert r is not None
        holding = self._clock() - s.last_cmd_ns > self.config.hold_after_s * 1e9
        flags = (Flag.TRUTH_VALID if r.truth else Flag.NONE) | (Flag.HOLDING if holding else Flag.NONE)
        state = State(cmd_seq=s.newest_cmd_seq, cmd_stamp_ns=s.newest_cmd_stamp_ns, tick=s.tick,
                      t_s=s.tick * self.config.step_s, theta_rad=r.theta_rad, theta_dot_rad_s=r.theta_dot_rad_s,
                      tau_mnm=r.tau_mnm, q_rad=r.q_rad if r.truth else (0.0,) * len(r.q_rad),
                      tip_m=r.tip_m if r.truth else (0.0,) * len(r.tip_m), rejected=r.rejected, clamped=r.clamped)
        self._send(s, lambda seq: encode(Header(kind=Kind.STATE, session=s.session, seq=seq, stamp_ns=self._clock(),
                                                flags=flags), state))

    def summary(self) -> str:
        """One line of counters (the CLI prints it at the end)."""
        faults = {f"in_{k}": v for k, v in self.inbound.counts.items()}
        faults.update({f"out_{k}": v for k, v in self.outbound.counts.items()})
        merged = dict(sorted({**self.counters, **faults}.items()))
        return ", ".join(f"{k}={v}" for k, v in merged.items()) or "nothing received"


# --- the plant FMU through fmpy ------------------------------------------------------------------

class FmuPlant:
    """``MicroIgesPlant.fmu`` (or any FMU with the plant's variables) as an :class:`EmulatedPlant`.

    The instance is created at the first :meth:`start` and reset at each later one. It is
    terminated but never freed: pythonfmu's free corrupts the interpreter (see cosim.master), and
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
