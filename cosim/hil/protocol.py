"""The HIL wire format, version 2: HELLO, WELCOME, COMMAND, STATE and BYE datagrams (pure, no I/O).

Every datagram is ``header | payload | tag``, little-endian, no padding (``docs/hil-protocol.md``
is the normative description, written for a robot driver that does not read this code):

- header ``<4sBBHIIQ`` (24 bytes): magic ``b"MIHL"``, version 2, kind, flags, session id, sequence
  number (per sender and session, +1 per datagram), sender's monotonic timestamp in ns;
- payload: fixed per kind, except COMMAND, whose size follows its ``n_points`` (1..PLAN_POINTS);
- tag: the first 16 bytes of HMAC-SHA256 over header and payload (:mod:`cosim.hil.keys`): with
  the hello key for HELLO and WELCOME, the session key for the rest.

:func:`encode` builds a datagram; :func:`decode` checks and parses one, in the documented order
(size, magic, version, kind, size of that kind, session key known, tag, finite numbers), and
raises :class:`ProtocolError` with a :class:`DropReason` for the first failed check. Decoding never
raises anything else, whatever the bytes (the tests fuzz it). Address, session state and
sequence numbers are the caller's checks (link and emulator), after these.
"""

from __future__ import annotations

import enum
import math
import struct
from typing import Callable, Sequence

from cosim.hil import keys
# The message records are the protocol's API too: re-exported here, where link, emulator and drivers look.
from cosim.hil.messages import (HELLO_KEYED, KIND_OF, VERSION, VERSION_1, Bye, Command, Flag, Header,  # noqa: F401
                                Hello, Kind, Message, Payload, Point, State, Welcome)
from plant_models.contract import PLAN_POINTS
from plant_models.params import JOINT_NAMES, MOTOR_NAMES, TORQUE_NAMES

MAGIC = b"MIHL"
N_MOTORS = 5
N_TORQUES = 6
N_JOINTS = 8
N_TIP = 3
if (len(MOTOR_NAMES), len(TORQUE_NAMES), len(JOINT_NAMES)) != (N_MOTORS, N_TORQUES, N_JOINTS):
    raise RuntimeError("the wire format's vector sizes no longer match plant_models.params")

HEADER = struct.Struct("<4sBBHIIQ")
TAG_BYTES = keys.TAG_BYTES
_U32_MAX = 0xFFFFFFFF
_U64_MAX = 0xFFFFFFFFFFFFFFFF
_I32 = (-(2 ** 31), 2 ** 31 - 1)


class DropReason(str, enum.Enum):
    """Why a received datagram was not used (the counters' keys)."""

    TRUNCATED = "truncated"        # shorter or longer than its kind's size
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"    # neither 2 nor 1
    VERSION_1 = "v1_datagram"      # a peer speaking version 1 (logged once per peer)
    BAD_KIND = "bad_kind"          # unknown kind, or a kind this side never receives
    BAD_POINTS = "bad_points"      # COMMAND: n_points outside 1..PLAN_POINTS
    UNKNOWN_SESSION = "unknown_session"  # no key for this session id (another or an old session)
    BAD_TAG = "bad_tag"            # the tag is not the HMAC of the bytes: forged, corrupted, other key
    NON_FINITE = "non_finite"      # a NaN or infinity in a number field (or brake_decel <= 0)
    FOREIGN_ADDRESS = "foreign_address"  # without a key only: not from the session's peer
    REPLAYED = "replayed"          # authentic but not new: a known HELLO nonce, or an old seq from another address
    DUPLICATE = "duplicate"        # the sequence number already used (from the session's peer)
    LATE = "late"                  # older than one already used (reordered or late; from the session's peer)
    STRAY = "stray"                # authentic, of this session, but not expected now (a second WELCOME)
    BEFORE_WELCOME = "before_welcome"  # adapter: a STATE of this session before its WELCOME (that was lost)


#: Reasons counted as ``auth_dropped``: the datagram could not be authenticated as new. A version-1
#: datagram carries no tag at all: unauthenticated, so it counts here too (and apart, as
#: ``v1_datagram``, for the one log line that tells an old driver what to do).
AUTH_REASONS = frozenset({DropReason.UNKNOWN_SESSION, DropReason.BAD_TAG, DropReason.REPLAYED,
                          DropReason.VERSION_1})


class ProtocolError(ValueError):
    """A datagram that is not a valid message; ``reason`` says which check failed."""

    def __init__(self, reason: DropReason, detail: str, *, version: int | None = None,
                 header: "Header | None" = None) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.version = version
        #: the header, when the size checks passed (the key and tag checks come after them)
        self.header = header


#: Fixed payload layouts (after the 24-byte header, before the tag). COMMAND: this head, then
#: n_points x POINT.
PAYLOAD_FORMATS: dict[Kind, struct.Struct] = {
    # step_s, noise_seed, tau_noise_scale, friction_scale, backlash_scale, stiffness_scale, theta0[5], nonce_a
    Kind.HELLO: struct.Struct(f"<di4d{N_MOTORS}d{keys.NONCE_BYTES}s"),
    # nonce_a (echoed), nonce_r
    Kind.WELCOME: struct.Struct(f"<{keys.NONCE_BYTES}s{keys.NONCE_BYTES}s"),
    # cmd_step, t_s, n_points, brake_decel
    Kind.COMMAND: struct.Struct("<IdId"),
    # cmd_seq, cmd_stamp_ns, tick, t_s, theta[5], theta_dot[5], tau[6], q[8], tip[3], rejected, clamped,
    # applied_step, applied_point
    Kind.STATE: struct.Struct(f"<IQId{N_MOTORS}d{N_MOTORS}d{N_TORQUES}d{N_JOINTS}d{N_TIP}dIIiI"),
    Kind.BYE: struct.Struct("<"),
}
#: One plan point of a COMMAND: theta[5] (rad), theta_dot[5] (rad/s).
POINT = struct.Struct(f"<{N_MOTORS}d{N_MOTORS}d")
_FIXED = HEADER.size + TAG_BYTES


def size_of(kind: Kind, n_points: int = PLAN_POINTS) -> int:
    """Whole datagram size of ``kind`` in bytes (a COMMAND's depends on its n_points)."""
    extra = POINT.size * n_points if kind == Kind.COMMAND else 0
    return _FIXED + PAYLOAD_FORMATS[kind].size + extra


#: Size of every fixed-size kind, and of a full 10-point COMMAND.
SIZES: dict[Kind, int] = {k: size_of(k) for k in Kind}
MIN_SIZE = min(_FIXED + f.size for f in PAYLOAD_FORMATS.values())
MAX_SIZE = max(SIZES.values())


def _vector(values: Sequence[float], n: int, name: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{name}: expected {n} values, got {len(out)}")
    return out


def _nonce(value: bytes, name: str) -> bytes:
    if not isinstance(value, (bytes, bytearray)) or len(value) != keys.NONCE_BYTES:
        raise ValueError(f"{name}: expected {keys.NONCE_BYTES} bytes, got {value!r}")
    return bytes(value)


def _payload_bytes(payload: Payload) -> bytes:
    """The packed payload; ValueError for a wrong length, a non-finite number or a bad range."""
    if isinstance(payload, Hello):
        fields = ([payload.step_s, payload.noise_seed, payload.tau_noise_scale, payload.friction_scale,
                   payload.backlash_scale, payload.stiffness_scale]
                  + _vector(payload.theta0_rad, N_MOTORS, "theta0_rad"))
        _finite(fields, "Hello")
        return PAYLOAD_FORMATS[Kind.HELLO].pack(*fields, _nonce(payload.nonce, "nonce"))
    if isinstance(payload, Welcome):
        return PAYLOAD_FORMATS[Kind.WELCOME].pack(_nonce(payload.nonce_a, "nonce_a"), _nonce(payload.nonce_r, "nonce_r"))
    if isinstance(payload, Command):
        n = len(payload.points)
        if not 1 <= n <= PLAN_POINTS:
            raise ValueError(f"Command.points: expected 1..{PLAN_POINTS} points, got {n}")
        if not (math.isfinite(payload.brake_decel) and payload.brake_decel > 0):
            raise ValueError(f"Command.brake_decel: expected a finite deceleration > 0 rad/s2, "
                             f"got {payload.brake_decel!r}")
        head = [payload.cmd_step, payload.t_s, n, payload.brake_decel]
        _finite(head, "Command")
        body = PAYLOAD_FORMATS[Kind.COMMAND].pack(*head)
        for j, p in enumerate(payload.points):
            values = (_vector(p.theta_rad, N_MOTORS, f"points[{j}].theta_rad")
                      + _vector(p.theta_dot_rad_s, N_MOTORS, f"points[{j}].theta_dot_rad_s"))
            _finite(values, f"Command.points[{j}]")
            body += POINT.pack(*values)
        return body
    if isinstance(payload, State):
        fields = ([payload.cmd_seq, payload.cmd_stamp_ns, payload.tick, payload.t_s]
                  + _vector(payload.theta_rad, N_MOTORS, "theta_rad")
                  + _vector(payload.theta_dot_rad_s, N_MOTORS, "theta_dot_rad_s")
                  + _vector(payload.tau_mnm, N_TORQUES, "tau_mnm") + _vector(payload.q_rad, N_JOINTS, "q_rad")
                  + _vector(payload.tip_m, N_TIP, "tip_m")
                  + [payload.rejected, payload.clamped, payload.applied_step, payload.applied_point])
        _finite(fields, "State")
        return PAYLOAD_FORMATS[Kind.STATE].pack(*fields)
    return b""


def _finite(fields: Sequence, what: str) -> None:
    if any(isinstance(v, float) and not math.isfinite(v) for v in fields):
        raise ValueError(f"{what}: expected finite numbers, got {list(fields)}")


def encode(header: Header, payload: Payload, key: bytes) -> bytes:
    """The datagram for ``header`` and ``payload``, tagged with ``key`` (the hello key for HELLO
    and WELCOME, the session key otherwise; the header's kind must match the payload).

    Raises:
        ValueError: a kind/payload mismatch, a vector of the wrong length, an integer out of
            its field's range, a non-finite number, a plan of no or too many points, or a
            brake_decel <= 0 (the receiver would drop it).
    """
    kind = KIND_OF[type(payload)]
    if header.kind != kind:
        raise ValueError(f"header.kind: expected {kind.name} for a {type(payload).__name__}, got {header.kind!r}")
    for name, value, top in (("session", header.session, _U32_MAX), ("seq", header.seq, _U32_MAX),
                             ("stamp_ns", header.stamp_ns, _U64_MAX)):
        if not 0 <= value <= top:
            raise ValueError(f"header.{name}: expected 0..{top}, got {value!r}")
    try:
        body = (HEADER.pack(MAGIC, header.version, int(kind), int(header.flags), header.session, header.seq,
                            header.stamp_ns)
                + _payload_bytes(payload))
    except struct.error as exc:
        raise ValueError(f"{type(payload).__name__}: a field is out of range: {exc}") from exc
    return body + keys.tag(key, body)


def peek_header(data: bytes, *, accept: Sequence[Kind] = tuple(Kind)) -> Header:
    """The header of ``data`` after the checks that need no key: size, magic, version, kind and
    the kind's size (for a COMMAND, its n_points). Raises :class:`ProtocolError`."""
    data = bytes(data)
    if len(data) < HEADER.size:
        raise ProtocolError(DropReason.TRUNCATED, f"{len(data)} bytes, shorter than any header")
    magic, version, kind_code, flags, session, seq, stamp_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(DropReason.BAD_MAGIC, f"expected {MAGIC!r}, got {magic!r}")
    if version == VERSION_1:
        raise ProtocolError(DropReason.VERSION_1, "version 1 datagram", version=version)
    if version != VERSION:
        raise ProtocolError(DropReason.BAD_VERSION, f"expected version {VERSION}, got {version}", version=version)
    try:
        kind = Kind(kind_code)
    except ValueError:
        raise ProtocolError(DropReason.BAD_KIND, f"unknown kind {kind_code}") from None
    if kind not in accept:
        raise ProtocolError(DropReason.BAD_KIND, f"kind {kind.name} is not received on this side")
    if kind == Kind.COMMAND:
        head = PAYLOAD_FORMATS[Kind.COMMAND]
        if len(data) < HEADER.size + head.size:
            raise ProtocolError(DropReason.TRUNCATED, f"COMMAND: {len(data)} bytes, shorter than its head")
        n = head.unpack_from(data, HEADER.size)[2]
        if not 1 <= n <= PLAN_POINTS:
            raise ProtocolError(DropReason.BAD_POINTS, f"COMMAND: n_points expected 1..{PLAN_POINTS}, got {n}")
        expected = size_of(kind, n)
    else:
        expected = SIZES[kind]
    if len(data) != expected:
        raise ProtocolError(DropReason.TRUNCATED, f"{kind.name}: expected {expected} bytes, got {len(data)}")
    return Header(kind=kind, session=session, seq=seq, stamp_ns=stamp_ns, flags=Flag(flags & 0xFFFF),
                  version=version)


def decode(data: bytes, key_for: Callable[[Header], bytes | None], *,
           accept: Sequence[Kind] = tuple(Kind)) -> Message:
    """Check and parse one datagram.

    Args:
        data: the datagram's bytes.
        key_for: the key that must have tagged a datagram with this (size-checked) header, or
            None when this side has none (e.g. a session it does not know): UNKNOWN_SESSION.
        accept: the kinds this side receives; any other kind is refused as BAD_KIND.

    Raises:
        ProtocolError: the first failed check, in this order: size below a header (TRUNCATED),
            magic, version (VERSION_1 for a version-1 peer), kind, n_points, size of that kind
            (TRUNCATED), key known (UNKNOWN_SESSION), tag (BAD_TAG), non-finite numbers.
    """
    data = bytes(data)
    header = peek_header(data, accept=accept)
    key = key_for(header)
    if key is None:
        raise ProtocolError(DropReason.UNKNOWN_SESSION, f"no key for session {header.session:08x}", header=header)
    body, received = data[:-TAG_BYTES], data[-TAG_BYTES:]
    if not keys.tag_ok(key, body, received):
        raise ProtocolError(DropReason.BAD_TAG, f"{header.kind.name}: the tag does not authenticate the datagram",
                            header=header)
    try:
        payload = _payload_from(header.kind, data)
    except _NonFinite as exc:
        raise ProtocolError(DropReason.NON_FINITE, f"{header.kind.name}: {exc}") from None
    return Message(header=header, payload=payload)


class _NonFinite(Exception):
    pass


def _check_finite(fields: Sequence, what: str) -> None:
    if any(isinstance(v, float) and not math.isfinite(v) for v in fields):
        raise _NonFinite(f"{what} carries a NaN or infinity")


def _payload_from(kind: Kind, data: bytes) -> Payload:
    m, t, j = N_MOTORS, N_TORQUES, N_JOINTS
    f = PAYLOAD_FORMATS[kind].unpack_from(data, HEADER.size)
    _check_finite(f, kind.name)
    if kind == Kind.HELLO:
        return Hello(step_s=f[0], noise_seed=f[1], tau_noise_scale=f[2], friction_scale=f[3],
                     backlash_scale=f[4], stiffness_scale=f[5], theta0_rad=tuple(f[6:6 + m]), nonce=f[6 + m])
    if kind == Kind.WELCOME:
        return Welcome(nonce_a=f[0], nonce_r=f[1])
    if kind == Kind.COMMAND:
        cmd_step, t_s, n, brake = f
        if brake <= 0:
            raise _NonFinite(f"brake_decel {brake!r} is not > 0")
        points = []
        for i in range(n):
            v = POINT.unpack_from(data, HEADER.size + PAYLOAD_FORMATS[kind].size + i * POINT.size)
            _check_finite(v, f"point {i}")
            points.append(Point(theta_rad=tuple(v[:m]), theta_dot_rad_s=tuple(v[m:])))
        return Command(cmd_step=cmd_step, t_s=t_s, brake_decel=brake, points=tuple(points))
    if kind == Kind.STATE:
        i = 4
        theta, theta_dot = tuple(f[i:i + m]), tuple(f[i + m:i + 2 * m])
        i += 2 * m
        tau, q, tip = tuple(f[i:i + t]), tuple(f[i + t:i + t + j]), tuple(f[i + t + j:i + t + j + N_TIP])
        i += t + j + N_TIP
        return State(cmd_seq=f[0], cmd_stamp_ns=f[1], tick=f[2], t_s=f[3], theta_rad=theta, theta_dot_rad_s=theta_dot,
                     tau_mnm=tau, q_rad=q, tip_m=tip, rejected=f[i], clamped=f[i + 1], applied_step=f[i + 2],
                     applied_point=f[i + 3])
    return Bye()


def brake_step(theta: Sequence[float], theta_dot: Sequence[float], brake_decel: float,
               step_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """One tick of the robot's braking law past the plan's end (per motor, from the last target).

    a = clip(-v/dt, -b, b); v' = v + a·dt (exactly 0 when |v + a·dt| <= 1e-12·max(1, |v|));
    theta' = theta + v·dt + a·dt²/2. Positions in rad, velocities in rad/s, b in rad/s².
    Same as ``fmu_controller.safety.stop_step`` (the controller's viability rows rely on it).
    """
    out_theta, out_v = [], []
    for th, v in zip(theta, theta_dot):
        a = min(max(-v / step_s, -brake_decel), brake_decel)
        v_new = v + a * step_s
        if abs(v_new) <= 1e-12 * max(1.0, abs(v)):
            v_new = 0.0
        out_theta.append(th + v * step_s + 0.5 * a * step_s * step_s)
        out_v.append(v_new)
    return tuple(out_theta), tuple(out_v)
