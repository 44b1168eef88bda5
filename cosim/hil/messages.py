"""The HIL protocol's messages (versions 2 and 3): kinds, header flags and one record per datagram kind.

What a datagram says, not its bytes: :mod:`cosim.hil.protocol` lays these records out on the wire
(and re-exports them, as the protocol's API); ``docs/hil-protocol.md`` is the normative description.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Union

#: The protocol version a caller gets when it names none (a header's default, the decoder's default):
#: version 2, so that code written for version 2 keeps speaking it.
VERSION = 2
#: Version 3: sessions open on their first COMMAND, the driver's own tick, RESTART notices.
VERSION_3 = 3
#: The versions :mod:`cosim.hil.protocol` lays out; a datagram of any other version is dropped.
VERSIONS = (VERSION, VERSION_3)
#: The previous version (CRC trailer, one point per command): recognised to log a clear line.
VERSION_1 = 1


class Kind(enum.IntEnum):
    """Message kinds (header byte 5)."""

    HELLO = 1    # adapter -> robot: open a session: start parameters and the adapter's nonce
    COMMAND = 2  # adapter -> robot: a plan of 1..10 points (the command is point 0)
    STATE = 3    # robot -> adapter: measured state after one robot tick, with the applied-point echo
    BYE = 4      # adapter -> robot: the session ends; the robot holds
    WELCOME = 5  # robot -> adapter: the answer to HELLO: both nonces (the session key follows from them)
    RESTART = 6  # robot -> adapter (version 3 only): "I do not know your session" (the driver restarted)


#: The kinds each version has; a kind code outside its version's set is unknown (``bad_kind``).
KINDS_OF_VERSION: dict[int, frozenset[Kind]] = {
    VERSION: frozenset(Kind) - {Kind.RESTART},
    VERSION_3: frozenset(Kind),
}


class Flag(enum.IntFlag):
    """Header flag bits (header bytes 6-7)."""

    NONE = 0
    HOLD = 1 << 0         # COMMAND: hold the last target with zero velocity; the plan is discarded
    TRUTH_VALID = 1 << 1  # STATE: q and tip carry true values (a simulator); else all zero
    HOLDING = 1 << 2      # STATE: the robot is holding (no command within its own watchdog)
    FAULT = 1 << 3        # STATE: the robot driver reports a fault; the state is still measured
    RESUME = 1 << 4       # HELLO (v3): a later session of the same run: a simulator keeps its plant as it is
    REFUSED = 1 << 5      # WELCOME (v3): the driver refuses the session; refuse_reason says why


class RefuseReason(enum.IntEnum):
    """Why a v3 driver refuses a session (WELCOME ``refuse_reason``, with flag REFUSED)."""

    ACCEPTED = 0
    STEP_S = 1   # the HELLO's step_s is not 0.01
    BUSY = 2     # the driver cannot serve now
    FAULT = 3    # the robot is in a fault


@dataclass(frozen=True, kw_only=True)
class Header:
    """The common header. ``stamp_ns``: the sender's monotonic clock when it sent, ns."""

    kind: Kind
    session: int
    seq: int
    stamp_ns: int
    flags: Flag = Flag.NONE
    version: int = VERSION


@dataclass(frozen=True, kw_only=True)
class Hello:
    """Opens a session. A simulator applies every field; a real robot applies none of the
    simulation-only ones (noise_seed, the scales) and never moves because of ``theta0_rad``.
    ``nonce``: the adapter's fresh 16 random bytes."""

    step_s: float
    noise_seed: int
    tau_noise_scale: float
    friction_scale: float
    backlash_scale: float
    stiffness_scale: float
    theta0_rad: tuple[float, ...]
    nonce: bytes


#: Bytes of a v3 driver's boot id (WELCOME, RESTART).
BOOT_ID_BYTES = 8


@dataclass(frozen=True, kw_only=True)
class Welcome:
    """The robot's answer to HELLO: the adapter's nonce echoed and the robot's fresh nonce.

    Version 3 only (version 2 carries none of them; they keep their defaults there):
    ``tick_ns``: the driver's control tick, ns (1 000 000 .. 10 000 000 is what an adapter
    accepts); ``refuse_reason``: a :class:`RefuseReason` code (with flag REFUSED); ``boot_id``:
    8 bytes drawn once per driver process (a new one says the driver restarted).
    """

    nonce_a: bytes
    nonce_r: bytes
    tick_ns: int = 0
    refuse_reason: int = 0
    boot_id: bytes = bytes(BOOT_ID_BYTES)


@dataclass(frozen=True, kw_only=True)
class Point:
    """One plan point: motor positions (5, rad) and velocities (5, rad/s)."""

    theta_rad: tuple[float, ...]
    theta_dot_rad_s: tuple[float, ...]


@dataclass(frozen=True, kw_only=True)
class Command:
    """A plan for the robot: ``points[0]`` is the state at the end of step ``cmd_step``
    (t_s = cmd_step·step_s), ``points[j]`` at the end of step cmd_step + j. ``brake_decel``
    (rad/s², > 0): what the robot brakes with past the last point."""

    cmd_step: int
    t_s: float
    brake_decel: float
    points: tuple[Point, ...]


@dataclass(frozen=True, kw_only=True)
class State:
    """One robot tick's measurement.

    ``cmd_seq``/``cmd_stamp_ns``: header seq and stamp of the newest command applied (0, 0
    before the first), so the adapter measures the round trip on its own clock. ``tick``: robot
    ticks since the session opened, ``t_s`` = tick·step_s. ``q_rad``/``tip_m``: true joint
    angles (8) and tip (3) when the header has TRUTH_VALID, else zeros. ``rejected``/``clamped``:
    the driver's counts of commands it rejected or clamped. ``applied_step``/``applied_point``:
    the cmd_step of the plan whose point j the robot had applied at this measurement (-1, 0
    before any; j >= n_points: braking past the plan's end).

    Version 3 only (zero in version 2): ``sample_lag_ns``: sample time minus the time of the
    echoed plan point, ns; ``missed_commands``: plan steps of this session that began with no new
    plan; ``interp_clamps``: driver ticks whose reference acceleration was clamped;
    ``missed_ticks``: driver ticks skipped because the driver ran late.
    """

    cmd_seq: int
    cmd_stamp_ns: int
    tick: int
    t_s: float
    theta_rad: tuple[float, ...]
    theta_dot_rad_s: tuple[float, ...]
    tau_mnm: tuple[float, ...]
    q_rad: tuple[float, ...]
    tip_m: tuple[float, ...]
    rejected: int
    clamped: int
    applied_step: int = -1
    applied_point: int = 0
    sample_lag_ns: int = 0
    missed_commands: int = 0
    interp_clamps: int = 0
    missed_ticks: int = 0


@dataclass(frozen=True, kw_only=True)
class Bye:
    """Ends the session (no payload)."""


@dataclass(frozen=True, kw_only=True)
class Restart:
    """Version 3, robot -> adapter: the driver does not know the session of a COMMAND or BYE it
    received (it restarted). ``boot_id``: the driver's; ``seen_seq``: that datagram's header seq.
    The header's session is that datagram's session; tagged with the hello key."""

    boot_id: bytes
    seen_seq: int


Payload = Union[Hello, Welcome, Command, State, Bye, Restart]
KIND_OF = {Hello: Kind.HELLO, Welcome: Kind.WELCOME, Command: Kind.COMMAND, State: Kind.STATE, Bye: Kind.BYE,
           Restart: Kind.RESTART}
#: Kinds tagged with the hello key (sent before, or without, a session key).
HELLO_KEYED = frozenset({Kind.HELLO, Kind.WELCOME, Kind.RESTART})


@dataclass(frozen=True, kw_only=True)
class Message:
    header: Header
    payload: Payload
