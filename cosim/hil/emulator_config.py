"""The robot emulator's settings: where it listens, how it ticks, its key, and the link faults it
injects (:class:`EmulatorConfig`, :class:`FaultConfig`; re-exported by :mod:`cosim.hil.emulator`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cosim.hil.errors import HilConfigError
from cosim.hil.spec import DEFAULT_PORT
from plant_models.params import MOTOR_NAMES

__all__ = ["EmulatorConfig", "EmulatorConfigError", "FaultConfig"]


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
        protocol: the HIL protocol version served, 2 or 3 (``--protocol``); with 2 the emulator
            is the version-2 robot exactly (the options below keep their defaults).
        tick_ms: version 3: the driver's control tick, ms, 1..10 (``--tick-ms``); the plant is
            stepped with it. The plan clock stays at ``step_s``.
        brake_decel_rad_s2: version 3: the driver's own braking deceleration, rad/s², used with
            no plan (a new or restarted driver) and as the interpolator's clamp then.
        restart_at_s: version 3: simulated driver restarts, each at this time (s) after the
            plant (re)started, i.e. of the run's session time (``--restart-at``).
        restart_gap_ms: how long the restarted driver's socket stays closed, ms.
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
    protocol: int = 3
    tick_ms: float = 10.0
    brake_decel_rad_s2: float = 100.0
    restart_at_s: tuple[float, ...] = ()
    restart_gap_ms: float = 100.0

    def __post_init__(self) -> None:
        self._check_v3()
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

    def _check_v3(self) -> None:
        if self.protocol not in (2, 3) or isinstance(self.protocol, bool):
            raise EmulatorConfigError(f"protocol (--protocol): expected 2 or 3, got {self.protocol!r}")
        t = self.tick_ms
        if isinstance(t, bool) or not (isinstance(t, (int, float)) and math.isfinite(t) and 1.0 <= t <= 10.0):
            raise EmulatorConfigError(f"tick_ms (--tick-ms): expected a driver tick of 1 to 10 ms, got {t!r}")
        b = self.brake_decel_rad_s2
        if isinstance(b, bool) or not (isinstance(b, (int, float)) and math.isfinite(b) and b > 0):
            raise EmulatorConfigError(f"brake_decel_rad_s2 (--brake-decel): expected a finite deceleration > 0 "
                                      f"rad/s2, got {b!r}")
        at = self.restart_at_s
        if not isinstance(at, tuple):
            raise EmulatorConfigError(f"restart_at_s (--restart-at): expected a tuple of times in s, got {at!r}")
        for value in at:
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                               and 0.0 < value <= 1e6):
                raise EmulatorConfigError(f"restart_at_s (--restart-at): expected session times in (0, 1e6] s, "
                                          f"got {value!r}")
        g = self.restart_gap_ms
        if isinstance(g, bool) or not (isinstance(g, (int, float)) and math.isfinite(g) and 0.0 <= g <= 60_000.0):
            raise EmulatorConfigError(f"restart_gap_ms (--restart-gap-ms): expected 0 to 60000 ms, got {g!r}")
        if g != 100.0 and not at:
            raise EmulatorConfigError(f"restart_gap_ms (--restart-gap-ms): {g!r} given without restart_at_s "
                                      f"(--restart-at); expected both or neither")
        if self.protocol == 2:
            for name, value, default in (("tick_ms (--tick-ms)", t, 10.0), ("restart_at_s (--restart-at)", at, ())):
                if value != default:
                    raise EmulatorConfigError(f"{name}: {value!r} needs protocol 3; expected {default!r} with "
                                              f"--protocol 2 (a version-2 robot ticks with the plan clock and "
                                              f"never restarts)")

    @property
    def tick_ns(self) -> int:
        """The driver's tick, ns (what a v3 WELCOME carries)."""
        return int(round(self.tick_ms * 1e6))

    def __repr__(self) -> str:  # never print the key
        return (f"EmulatorConfig(host={self.host!r}, port={self.port}, key={'yes' if self.psk else 'none'}, "
                f"faults={self.faults!r}, stall_motor={self.stall_motor!r}, stall_at_s={self.stall_at_s!r}, "
                f"tap_port={self.tap_port!r}, protocol={self.protocol}, tick_ms={self.tick_ms!r}, "
                f"brake_decel_rad_s2={self.brake_decel_rad_s2!r}, restart_at_s={self.restart_at_s!r}, "
                f"restart_gap_ms={self.restart_gap_ms!r})")
