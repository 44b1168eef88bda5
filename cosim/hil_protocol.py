"""The hardware-in-the-loop wire format: HELLO, COMMAND, STATE and BYE datagrams (pure, no I/O).

Every datagram is ``header | payload | crc32``, little-endian, no padding (``docs/hil-protocol.md``
is the normative description, written for a robot driver that does not read this code):

- header ``<4sBBHIIQ`` (24 bytes): magic ``b"MIHL"``, version, kind, flags, session id, sequence
  number (per sender and session, +1 per datagram), sender's monotonic timestamp in ns;
- payload: fixed per kind (:data:`PAYLOAD_FORMATS`);
- trailer ``<I``: CRC-32 (zlib) of header and payload.

:func:`encode` builds a datagram from a message record, :func:`decode` checks and parses one and
raises :class:`ProtocolError` with a :class:`DropReason` for anything malformed: short or long,
wrong magic, version, kind or checksum, non-finite numbers. Decoding never raises anything else,
whatever the bytes (the tests fuzz it).
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass
from typing import Sequence, Union

from plant_models.params import JOINT_NAMES, MOTOR_NAMES, TORQUE_NAMES

MAGIC = b"MIHL"
#: Protocol version this module speaks; a datagram of any other version is dropped.
VERSION = 1
N_MOTORS = 5
N_TORQUES = 6
N_JOINTS = 8
N_TIP = 3
if (len(MOTOR_NAMES), len(TORQUE_NAMES), len(JOINT_NAMES)) != (N_MOTORS, N_TORQUES, N_JOINTS):
    raise RuntimeError("the wire format's vector sizes no longer match plant_models.params")

HEADER = struct.Struct("<4sBBHIIQ")
CRC = struct.Struct("<I")
_U32_MAX = 0xFFFFFFFF
_U64_MAX = 0xFFFFFFFFFFFFFFFF


class Kind(enum.IntEnum):
    """Message kinds (header byte 5)."""

    HELLO = 1    # adapter -> robot: open a session, with the start parameters
    COMMAND = 2  # adapter -> robot: desired positions and velocity feed-forward for one step
    STATE = 3    # robot -> adapter: measured state after one robot tick
    BYE = 4      # adapter -> robot: the session ends; the robot holds


class Flag(enum.IntFlag):
    """Header flag bits (header bytes 6-7)."""

    NONE = 0
    HOLD = 1 << 0         # COMMAND: hold the last commanded position with zero velocity
    TRUTH_VALID = 1 << 1  # STATE: q and tip carry true values (a simulator); else all zero
    HOLDING = 1 << 2      # STATE: the robot is holding (no command within its own watchdog)
    FAULT = 1 << 3        # STATE: the robot driver reports a fault; the state is still measured


class DropReason(str, enum.Enum):
    """Why a received datagram was not used (the counters' keys)."""

    TRUNCATED = "truncated"        # shorter or longer than its kind's fixed size
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    BAD_KIND = "bad_kind"          # unknown kind, or a kind this side never receives
    BAD_CHECKSUM = "bad_checksum"
    NON_FINITE = "non_finite"      # a NaN or infinity in a number field
    FOREIGN_ADDRESS = "foreign_address"  # not from the peer of the session
    WRONG_SESSION = "wrong_session"
    DUPLICATE = "duplicate"        # the sequence number already used
    LATE = "late"                  # older than one already used (reordered or late)


class ProtocolError(ValueError):
    """A datagram that is not a valid message; ``reason`` says which check failed."""

    def __init__(self, reason: DropReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


#: Payload layout per kind (after the 24-byte header, before the CRC).
PAYLOAD_FORMATS: dict[Kind, struct.Struct] = {
    # step_s, noise_seed, tau_noise_scale, friction_scale, backlash_scale, stiffness_scale, theta0[5]
    Kind.HELLO: struct.Struct(f"<di4d{N_MOTORS}d"),
    # step k, t_s, theta_cmd[5], theta_dot_cmd[5]
    Kind.COMMAND: struct.Struct(f"<Id{N_MOTORS}d{N_MOTORS}d"),
    # cmd_seq, cmd_stamp_ns, tick, t_s, theta[5], theta_dot[5], tau[6], q[8], tip[3], rejected, clamped
    Kind.STATE: struct.Struct(f"<IQId{N_MOTORS}d{N_MOTORS}d{N_TORQUES}d{N_JOINTS}d{N_TIP}dII"),
    Kind.BYE: struct.Struct("<"),
}
#: Whole datagram size per kind, bytes.
SIZES: dict[Kind, int] = {k: HEADER.size + f.size + CRC.size for k, f in PAYLOAD_FORMATS.items()}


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
    simulation-only ones (noise_seed, the scales) and never moves because of ``theta0_rad``."""

    step_s: float
    noise_seed: int
    tau_noise_scale: float
    friction_scale: float
    backlash_scale: float
    stiffness_scale: float
    theta0_rad: tuple[float, ...]


@dataclass(frozen=True, kw_only=True)
class Command:
    """The command for step ``step`` (t_s = step·step_s): positions (5, rad) for the end of the
    step and velocity feed-forward (5, rad/s)."""

    step: int
    t_s: float
    theta_cmd_rad: tuple[float, ...]
    theta_dot_cmd_rad_s: tuple[float, ...]


@dataclass(frozen=True, kw_only=True)
class State:
    """One robot tick's measurement.

    ``cmd_seq``/``cmd_stamp_ns``: header seq and stamp of the newest command applied (0, 0
    before the first), so the adapter measures the round trip on its own clock. ``tick``: robot
    ticks since the session opened, ``t_s`` = tick·step_s. ``q_rad``/``tip_m``: true joint
    angles (8) and tip (3) when the header has TRUTH_VALID, else zeros. ``rejected``/``clamped``:
    the driver's counts of commands it rejected (non-finite) or clamped (outside its limits).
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


@dataclass(frozen=True, kw_only=True)
class Bye:
    """Ends the session (no payload)."""


Payload = Union[Hello, Command, State, Bye]
_KIND_OF = {Hello: Kind.HELLO, Command: Kind.COMMAND, State: Kind.STATE, Bye: Kind.BYE}


@dataclass(frozen=True, kw_only=True)
class Message:
    header: Header
    payload: Payload


def _vector(values: Sequence[float], n: int, name: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{name}: expected {n} values, got {len(out)}")
    return out


def _payload_fields(payload: Payload) -> list[float | int]:
    if isinstance(payload, Hello):
        return ([payload.step_s, payload.noise_seed, payload.tau_noise_scale, payload.friction_scale,
                 payload.backlash_scale, payload.stiffness_scale]
                + _vector(payload.theta0_rad, N_MOTORS, "theta0_rad"))
    if isinstance(payload, Command):
        return ([payload.step, payload.t_s] + _vector(payload.theta_cmd_rad, N_MOTORS, "theta_cmd_rad")
                + _vector(payload.theta_dot_cmd_rad_s, N_MOTORS, "theta_dot_cmd_rad_s"))
    if isinstance(payload, State):
        return ([payload.cmd_seq, payload.cmd_stamp_ns, payload.tick, payload.t_s]
                + _vector(payload.theta_rad, N_MOTORS, "theta_rad")
                + _vector(payload.theta_dot_rad_s, N_MOTORS, "theta_dot_rad_s")
                + _vector(payload.tau_mnm, N_TORQUES, "tau_mnm") + _vector(payload.q_rad, N_JOINTS, "q_rad")
                + _vector(payload.tip_m, N_TIP, "tip_m") + [payload.rejected, payload.clamped])
    return []


def encode(header: Header, payload: Payload) -> bytes:
    """The datagram for ``header`` and ``payload`` (the header's kind must match the payload).

    Raises:
        ValueError: a kind/payload mismatch, a vector of the wrong length, an integer out of
            its field's range, or a non-finite number (the receiver would drop it).
    """
    kind = _KIND_OF[type(payload)]
    if header.kind != kind:
        raise ValueError(f"header.kind: expected {kind.name} for a {type(payload).__name__}, got {header.kind!r}")
    for name, value, top in (("session", header.session, _U32_MAX), ("seq", header.seq, _U32_MAX),
                             ("stamp_ns", header.stamp_ns, _U64_MAX)):
        if not 0 <= value <= top:
            raise ValueError(f"header.{name}: expected 0..{top}, got {value!r}")
    fields = _payload_fields(payload)
    if any(isinstance(v, float) and not math.isfinite(v) for v in fields):
        raise ValueError(f"{type(payload).__name__}: expected finite numbers, got {fields}")
    try:
        body = (HEADER.pack(MAGIC, header.version, int(kind), int(header.flags), header.session, header.seq,
                            header.stamp_ns)
                + PAYLOAD_FORMATS[kind].pack(*fields))
    except struct.error as exc:
        raise ValueError(f"{type(payload).__name__}: a field is out of range: {exc}") from exc
    return body + CRC.pack(zlib.crc32(body))


def decode(data: bytes, *, accept: Sequence[Kind] = tuple(Kind)) -> Message:
    """Check and parse one datagram.

    Args:
        data: the datagram's bytes.
        accept: the kinds this side receives; any other kind is refused as BAD_KIND.

    Raises:
        ProtocolError: the first failed check, in this order: size below a header (TRUNCATED),
            magic, version, kind, size of that kind (TRUNCATED), checksum, non-finite numbers.
    """
    data = bytes(data)
    if len(data) < HEADER.size + CRC.size:
        raise ProtocolError(DropReason.TRUNCATED, f"{len(data)} bytes, shorter than any message")
    magic, version, kind_code, flags, session, seq, stamp_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(DropReason.BAD_MAGIC, f"expected {MAGIC!r}, got {magic!r}")
    if version != VERSION:
        raise ProtocolError(DropReason.BAD_VERSION, f"expected version {VERSION}, got {version}")
    try:
        kind = Kind(kind_code)
    except ValueError:
        raise ProtocolError(DropReason.BAD_KIND, f"unknown kind {kind_code}") from None
    if kind not in accept:
        raise ProtocolError(DropReason.BAD_KIND, f"kind {kind.name} is not received on this side")
    if len(data) != SIZES[kind]:
        raise ProtocolError(DropReason.TRUNCATED, f"{kind.name}: expected {SIZES[kind]} bytes, got {len(data)}")
    body, (crc,) = data[:-CRC.size], CRC.unpack_from(data, len(data) - CRC.size)
    if zlib.crc32(body) != crc:
        raise ProtocolError(DropReason.BAD_CHECKSUM, f"crc32 {zlib.crc32(body):#010x} != {crc:#010x}")
    fields = PAYLOAD_FORMATS[kind].unpack_from(data, HEADER.size)
    if any(isinstance(v, float) and not math.isfinite(v) for v in fields):
        raise ProtocolError(DropReason.NON_FINITE, f"{kind.name} carries a NaN or infinity")
    header = Header(kind=kind, session=session, seq=seq, stamp_ns=stamp_ns, flags=Flag(flags), version=version)
    return Message(header=header, payload=_payload_from(kind, fields))


def _payload_from(kind: Kind, f: tuple) -> Payload:
    m, t, j = N_MOTORS, N_TORQUES, N_JOINTS
    if kind == Kind.HELLO:
        return Hello(step_s=f[0], noise_seed=f[1], tau_noise_scale=f[2], friction_scale=f[3],
                     backlash_scale=f[4], stiffness_scale=f[5], theta0_rad=tuple(f[6:6 + m]))
    if kind == Kind.COMMAND:
        return Command(step=f[0], t_s=f[1], theta_cmd_rad=tuple(f[2:2 + m]), theta_dot_cmd_rad_s=tuple(f[2 + m:2 + 2 * m]))
    if kind == Kind.STATE:
        i = 4
        theta, theta_dot = tuple(f[i:i + m]), tuple(f[i + m:i + 2 * m])
        i += 2 * m
        tau, q, tip = tuple(f[i:i + t]), tuple(f[i + t:i + t + j]), tuple(f[i + t + j:i + t + j + N_TIP])
        i += t + j + N_TIP
        return State(cmd_seq=f[0], cmd_stamp_ns=f[1], tick=f[2], t_s=f[3], theta_rad=theta, theta_dot_rad_s=theta_dot,
                     tau_mnm=tau, q_rad=q, tip_m=tip, rejected=f[i], clamped=f[i + 1])
    return Bye()
