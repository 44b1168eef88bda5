"""What the emulator tests drive a :class:`RobotEmulator` with instead of time and a plant: a
settable clock, a perfect servo and a loopback socket."""

from __future__ import annotations

import socket

from cosim.hil.emulator import PlantReading

THETA0 = (0.0, 3.6, 0.0, 40.5, 0.0)


class Clock:
    """The emulator's clock (ns), moved by the test."""

    def __init__(self, start_ns: int) -> None:
        self.now = start_ns

    def __call__(self) -> int:
        return self.now


class ScriptedPlant:
    """A perfect servo: the measured state is the reference it was sent; records every reference
    and counts its (re)starts."""

    def __init__(self) -> None:
        self.theta, self.vel = THETA0, (0.0,) * 5
        self.sent: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
        self.starts = 0

    def _reading(self) -> PlantReading:
        return PlantReading(theta_rad=tuple(self.theta), theta_dot_rad_s=tuple(self.vel), tau_mnm=(0.0,) * 6,
                            q_rad=(0.0,) * 8, tip_m=(0.0,) * 3, truth=False)

    def start(self, hello):
        self.starts += 1
        self.theta, self.vel = tuple(hello.theta0_rad), (0.0,) * 5
        return self._reading()

    def step(self, cmd, vel):
        self.sent.append((tuple(cmd), tuple(vel)))
        self.theta, self.vel = tuple(cmd), tuple(vel)
        return self._reading()

    def close(self) -> None:
        pass


def loopback_socket() -> socket.socket:
    """A UDP socket bound to a free loopback port."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s
