"""The robot emulator: the simulated plant behind the HIL protocol (version 3 by default, or 2),
ticking on the wall clock.

``python -m cosim emulate`` runs :class:`RobotEmulator` with :class:`FmuPlant`
(``MicroIgesPlant.fmu`` through fmpy; with a driver tick other than 10 ms, :class:`ModelPlant`,
the model the FMU wraps, in process). With ``protocol=3`` the robot is
:class:`cosim.hil.robot_driver.DriverV3` (sessions open on their first COMMAND, the driver's own
tick with an interpolated reference, RESTART notices, simulated driver restarts); this class
keeps the socket, the fault channels and the counters. With ``protocol=2`` the robot is
:class:`cosim.hil.robot_driver_v2.DriverV2`, the version-2 robot exactly (HELLO opens a session
and restarts the plant, one tick and one STATE every 10 ms).

With a key, the tag authenticates, not the source address: an authentic new command from
another address is applied but counted (``foreign_applied``); an authentic old one from another
address is a replay (``auth_dropped``).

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
from cosim.hil.protocol import MAX_SIZE, DropReason, ProtocolError
from cosim.hil.robot_driver import DriverV3
from cosim.hil.robot_driver_v2 import DriverV2
from plant_models.params import MOTOR_NAMES

log = logging.getLogger(__name__)

__all__ = ["EmulatedPlant", "EmulatorConfig", "EmulatorConfigError", "FaultConfig", "FaultyChannel", "FmuPlant",
           "ModelPlant", "PlantError", "PlantReading", "RobotEmulator"]

_RECV_BYTES = MAX_SIZE + 1024
_IDLE_WAIT_S = 0.05      # longest select() wait, so a stop request is seen promptly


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
        self._sock: socket.socket | None = None
        self._queue: list[tuple[int, int, str, bytes, tuple]] = []  # (time, order, direction, data, address)
        self._order = itertools.count()
        self._v1_logged: set[tuple] = set()
        self._stall_index = MOTOR_NAMES.index(config.stall_motor) if config.stall_motor else None
        self._bound_address: tuple[str, int] | None = None
        #: Drops by DropReason value, plus ticks, states_sent, commands_applied, missed_commands,
        #: plan_points_followed, braking_ticks, foreign_applied, sessions, hello_refused,
        #: tick_overruns, plant_errors, received, send_errors, recv_errors, tapped; version 3:
        #: pending_sessions, welcomes_repeated, interp_clamps, missed_ticks, restarts,
        #: restart_notices, restart_notices_withheld, lost_in_restart.
        self.counters: collections.Counter[str] = collections.Counter()
        self.stall_injected_tick: int | None = None
        self.stall_injected_applied_step: int | None = None
        #: The robot driver of the protocol served.
        self.driver: DriverV2 | DriverV3 = DriverV3(self) if config.protocol == 3 else DriverV2(self)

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
            event = self.driver.next_event_ns()
            if event is not None:
                events.append(event)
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
        self._tick_if_due()  # what the fault channels made due is released tick by tick (release_due)
        self.release_due()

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

    def stall_injected(self, *, tick: int, applied_step: int) -> None:
        """The driver froze the stalled motor: ``tick`` of the first STATE measured so, and its applied_step."""
        self.stall_injected_tick, self.stall_injected_applied_step = tick, applied_step

    def note_version_1(self, exc: ProtocolError, address: tuple) -> None:
        """One log line per peer address that speaks version 1."""
        if exc.reason == DropReason.VERSION_1 and address not in self._v1_logged:
            self._v1_logged.add(address)
            log.error("peer at %s:%d speaks HIL protocol v1; this side speaks v%d (authenticated plan "
                      "streaming): update the adapter (rebuild HilAdapter.fmu)", *address, self.config.protocol)

    def release_due(self, until_ns: int | None = None) -> None:
        """Deliver (and send) what is due by ``until_ns`` (default: now), in time order."""
        now = self._clock() if until_ns is None else until_ns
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

    # --- messages and ticks: the driver's ----------------------------------------------------

    def handle(self, data: bytes, address: tuple) -> None:
        """Handle one datagram delivered to the robot (after the fault channel) from ``address``:
        checked in the documented order, then dropped and counted or acted on. Never raises."""
        self.driver.handle(data, tuple(address[:2]))

    def _tick_if_due(self) -> None:
        self.driver.tick_if_due()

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
