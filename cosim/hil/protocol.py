"""The HIL wire format, versions 2 and 3: HELLO, WELCOME, COMMAND, STATE, BYE and (v3) RESTART
datagrams (pure, no I/O).

Every datagram is ``header | payload | tag``, little-endian, no padding (``docs/hil-protocol.md``
is the normative description, written for a robot driver that does not read this code):

- header ``<4sBBHIIQ`` (24 bytes): magic ``b"MIHL"``, version (2 or 3), kind, flags, session id,
  sequence number (per sender and session, +1 per datagram), sender's monotonic timestamp in ns;
- payload: fixed per kind and version, except COMMAND, whose size follows its ``n_points``
  (1..PLAN_POINTS). Version 3 differs from 2 in WELCOME (+ tick_ns, refuse_reason, boot_id),
  STATE (+ sample_lag_ns, missed_commands, interp_clamps, missed_ticks) and the RESTART kind;
- tag: the first 16 bytes of HMAC-SHA256 over header and payload (:mod:`cosim.hil.keys`, with
  that version's labels): with the hello key for HELLO, WELCOME and RESTART, the session key for
  the rest.

:func:`encode` lays a datagram out by its header's version; :func:`decode` checks and parses one
of the versions its caller speaks, in the documented order (size, magic, version, kind, size of
that kind, session key known, tag, finite numbers), and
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
from cosim.hil.messages import (BOOT_ID_BYTES, HELLO_KEYED, KIND_OF, KINDS_OF_VERSION, VERSION,  # noqa: F401
                                VERSION_1, VERSION_3, VERSIONS, Bye, Command, Flag, Header, Hello, Kind, Message,
                                Payload, Point, RefuseReason, Restart, State, Welcome)
# The layout (header, payload formats, sizes) is the protocol's API too.
from cosim.hil.wire_layout import (FIXED_BYTES, FORMATS, HEADER, MAGIC, MAX_SIZE, MIN_SIZE, N_JOINTS,  # noqa: F401
                                   N_MOTORS, N_TIP, N_TORQUES, PAYLOAD_FORMATS, PAYLOAD_FORMATS_V3, POINT, SIZES,
                                   SIZES_V3, TAG_BYTES, U32_MAX, U64_MAX, formats_of, size_of)
from plant_models.contract import PLAN_POINTS


class DropReason(str, enum.Enum):
    """Why a received datagram was not used (the counters' keys)."""

    TRUNCATED = "truncated"        # shorter or longer than its kind's size
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"    # not a version this side speaks (nor 1)
    VERSION_1 = "v1_datagram"      # a peer speaking version 1 (logged once per peer)
    BAD_KIND = "bad_kind"          # a kind code unknown to the datagram's version
    WRONG_DIRECTION = "wrong_direction"  # a known kind this side never receives (a COMMAND sent to the adapter)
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
#: ``v1_datagram``, for the one log line that tells an old driver what to do). A kind sent the
#: wrong way is no peer's honest mistake (a reflected or forged datagram), so it counts here too.
AUTH_REASONS = frozenset({DropReason.UNKNOWN_SESSION, DropReason.BAD_TAG, DropReason.REPLAYED,
                          DropReason.VERSION_1, DropReason.WRONG_DIRECTION})


class ProtocolError(ValueError):
    """A datagram that is not a valid message; ``reason`` says which check failed."""

    def __init__(self, reason: DropReason, detail: str, *, version: int | None = None,
                 header: "Header | None" = None) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.version = version
        #: the header, when the size checks passed (the key and tag checks come after them)
        self.header = header




def _vector(values: Sequence[float], n: int, name: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{name}: expected {n} values, got {len(out)}")
    return out


def _nonce(value: bytes, name: str) -> bytes:
    if not isinstance(value, (bytes, bytearray)) or len(value) != keys.NONCE_BYTES:
        raise ValueError(f"{name}: expected {keys.NONCE_BYTES} bytes, got {value!r}")
    return bytes(value)


def _boot_id(value: bytes) -> bytes:
    if not isinstance(value, (bytes, bytearray)) or len(value) != BOOT_ID_BYTES:
        raise ValueError(f"boot_id: expected {BOOT_ID_BYTES} bytes, got {value!r}")
    return bytes(value)


#: Fields only version 3 carries, with the value a version-2 record must keep (it cannot carry another).
_V3_ONLY: dict[type, dict[str, object]] = {
    Welcome: {"tick_ns": 0, "refuse_reason": 0, "boot_id": bytes(BOOT_ID_BYTES)},
    State: {"sample_lag_ns": 0, "missed_commands": 0, "interp_clamps": 0, "missed_ticks": 0},
}


def _refuse_v3_fields_in_v2(payload: Payload) -> None:
    for name, default in _V3_ONLY.get(type(payload), {}).items():
        value = getattr(payload, name)
        if value != default:
            raise ValueError(f"{type(payload).__name__}.{name}: version 2 does not carry it; expected {default!r} "
                             f"in a version-2 datagram, got {value!r}")


def _payload_bytes(payload: Payload, version: int) -> bytes:
    """The packed payload of ``version``; ValueError for a wrong length, a non-finite number or a bad range."""
    formats = formats_of(version)
    if version == VERSION:
        _refuse_v3_fields_in_v2(payload)
    if isinstance(payload, Hello):
        fields = ([payload.step_s, payload.noise_seed, payload.tau_noise_scale, payload.friction_scale,
                   payload.backlash_scale, payload.stiffness_scale]
                  + _vector(payload.theta0_rad, N_MOTORS, "theta0_rad"))
        _finite(fields, "Hello")
        return formats[Kind.HELLO].pack(*fields, _nonce(payload.nonce, "nonce"))
    if isinstance(payload, Welcome):
        nonces = (_nonce(payload.nonce_a, "nonce_a"), _nonce(payload.nonce_r, "nonce_r"))
        if version == VERSION:
            return formats[Kind.WELCOME].pack(*nonces)
        return formats[Kind.WELCOME].pack(*nonces, payload.tick_ns, payload.refuse_reason, _boot_id(payload.boot_id))
    if isinstance(payload, Restart):
        if Kind.RESTART not in formats:
            raise ValueError(f"Restart: the RESTART kind does not exist in version {version} (version 3 only)")
        return formats[Kind.RESTART].pack(_boot_id(payload.boot_id), payload.seen_seq)
    if isinstance(payload, Command):
        n = len(payload.points)
        if not 1 <= n <= PLAN_POINTS:
            raise ValueError(f"Command.points: expected 1..{PLAN_POINTS} points, got {n}")
        if not (math.isfinite(payload.brake_decel) and payload.brake_decel > 0):
            raise ValueError(f"Command.brake_decel: expected a finite deceleration > 0 rad/s2, "
                             f"got {payload.brake_decel!r}")
        head = [payload.cmd_step, payload.t_s, n, payload.brake_decel]
        _finite(head, "Command")
        body = formats[Kind.COMMAND].pack(*head)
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
        if version == VERSION_3:
            fields += [payload.sample_lag_ns, payload.missed_commands, payload.interp_clamps, payload.missed_ticks]
        _finite(fields, "State")
        return formats[Kind.STATE].pack(*fields)
    return b""


def _finite(fields: Sequence, what: str) -> None:
    if any(isinstance(v, float) and not math.isfinite(v) for v in fields):
        raise ValueError(f"{what}: expected finite numbers, got {list(fields)}")


def encode(header: Header, payload: Payload, key: bytes) -> bytes:
    """The datagram for ``header`` and ``payload``, laid out by ``header.version`` (2 or 3) and
    tagged with ``key`` (that version's hello key for HELLO, WELCOME and RESTART, the session key
    otherwise; the header's kind must match the payload). Any other version byte is written with
    version 2's layout: how a test makes a well-formed datagram of a version nobody speaks.

    Raises:
        ValueError: a version outside a byte, a kind/payload mismatch, a kind or field the version does
            not carry (RESTART, or a v3-only field not at its default, in version 2), a vector of
            the wrong length, an integer out of its field's range, a non-finite number, a plan of
            no or too many points, or a brake_decel <= 0 (the receiver would drop it).
    """
    kind = KIND_OF[type(payload)]
    if header.kind != kind:
        raise ValueError(f"header.kind: expected {kind.name} for a {type(payload).__name__}, got {header.kind!r}")
    if not (isinstance(header.version, int) and 0 <= header.version <= 0xFF):
        raise ValueError(f"header.version: expected 0..255 (2 or 3 laid out as such), got {header.version!r}")
    for name, value, top in (("session", header.session, U32_MAX), ("seq", header.seq, U32_MAX),
                             ("stamp_ns", header.stamp_ns, U64_MAX)):
        if not 0 <= value <= top:
            raise ValueError(f"header.{name}: expected 0..{top}, got {value!r}")
    try:
        body = (HEADER.pack(MAGIC, header.version, int(kind), int(header.flags), header.session, header.seq,
                            header.stamp_ns)
                + _payload_bytes(payload, header.version if header.version in VERSIONS else VERSION))
    except struct.error as exc:
        raise ValueError(f"{type(payload).__name__}: a field is out of range: {exc}") from exc
    return body + keys.tag(key, body)


#: The kind codes each version knows.
_KIND_CODES: dict[int, frozenset[int]] = {v: frozenset(int(k) for k in kinds) for v, kinds in KINDS_OF_VERSION.items()}


def _check_versions(versions: Sequence[int]) -> None:
    if not versions or any(v not in VERSIONS for v in versions):
        raise ValueError(f"versions: expected a non-empty selection of {list(VERSIONS)}, got {versions!r}")


def peek_header(data: bytes, *, accept: Sequence[Kind] = tuple(Kind),
                versions: Sequence[int] = (VERSION,)) -> Header:
    """The header of ``data`` after the checks that need no key: size, magic, version (one of
    ``versions``), kind (known to that version, and in ``accept``) and the kind's size in that
    version (for a COMMAND, its n_points). Raises :class:`ProtocolError` (ValueError for a
    ``versions`` this module does not lay out)."""
    _check_versions(versions)
    data = bytes(data)
    if len(data) < HEADER.size:
        raise ProtocolError(DropReason.TRUNCATED, f"{len(data)} bytes, shorter than any header")
    magic, version, kind_code, flags, session, seq, stamp_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(DropReason.BAD_MAGIC, f"expected {MAGIC!r}, got {magic!r}")
    if version == VERSION_1:
        raise ProtocolError(DropReason.VERSION_1, "version 1 datagram", version=version)
    if version not in versions:
        raise ProtocolError(DropReason.BAD_VERSION, f"expected version {' or '.join(map(str, versions))}, "
                            f"got {version}", version=version)
    if kind_code not in _KIND_CODES[version]:
        raise ProtocolError(DropReason.BAD_KIND, f"unknown kind {kind_code} in version {version}", version=version)
    kind = Kind(kind_code)
    if kind not in accept:
        raise ProtocolError(DropReason.WRONG_DIRECTION, f"kind {kind.name} is not received on this side",
                            version=version)
    formats = FORMATS[version]
    if kind == Kind.COMMAND:
        head = formats[Kind.COMMAND]
        if len(data) < HEADER.size + head.size:
            raise ProtocolError(DropReason.TRUNCATED, f"COMMAND: {len(data)} bytes, shorter than its head")
        n = head.unpack_from(data, HEADER.size)[2]
        if not 1 <= n <= PLAN_POINTS:
            raise ProtocolError(DropReason.BAD_POINTS, f"COMMAND: n_points expected 1..{PLAN_POINTS}, got {n}")
        expected = size_of(kind, n, version)
    else:
        expected = size_of(kind, version=version)
    if len(data) != expected:
        raise ProtocolError(DropReason.TRUNCATED, f"{kind.name}: expected {expected} bytes, got {len(data)}")
    return Header(kind=kind, session=session, seq=seq, stamp_ns=stamp_ns, flags=Flag(flags & 0xFFFF),
                  version=version)


def decode(data: bytes, key_for: Callable[[Header], bytes | None], *,
           accept: Sequence[Kind] = tuple(Kind), versions: Sequence[int] = (VERSION,)) -> Message:
    """Check and parse one datagram.

    Args:
        data: the datagram's bytes.
        key_for: the key that must have tagged a datagram with this (size-checked) header, or
            None when this side has none (e.g. a session it does not know): UNKNOWN_SESSION.
            The header carries the version, so the key can be that version's.
        accept: the kinds this side receives; another kind its version knows is refused as
            WRONG_DIRECTION, a kind code the version does not know as BAD_KIND.
        versions: the protocol versions this side speaks (default: version 2 only); a datagram
            of another version is refused as BAD_VERSION (VERSION_1 for version 1).

    Returns:
        The message; its header's ``version`` says which version it was.

    Raises:
        ProtocolError: the first failed check, in this order: size below a header (TRUNCATED),
            magic, version (VERSION_1 for a version-1 peer), kind (BAD_KIND, WRONG_DIRECTION),
            n_points, size of that kind (TRUNCATED), key known (UNKNOWN_SESSION), tag
            (BAD_TAG), non-finite numbers.
        ValueError: ``versions`` names a version this module does not lay out (a caller's bug).
    """
    data = bytes(data)
    header = peek_header(data, accept=accept, versions=versions)
    key = key_for(header)
    if key is None:
        raise ProtocolError(DropReason.UNKNOWN_SESSION, f"no key for session {header.session:08x}", header=header)
    body, received = data[:-TAG_BYTES], data[-TAG_BYTES:]
    if not keys.tag_ok(key, body, received):
        raise ProtocolError(DropReason.BAD_TAG, f"{header.kind.name}: the tag does not authenticate the datagram",
                            header=header)
    try:
        payload = _payload_from(header.kind, data, header.version)
    except _NonFinite as exc:
        raise ProtocolError(DropReason.NON_FINITE, f"{header.kind.name}: {exc}") from None
    return Message(header=header, payload=payload)


class _NonFinite(Exception):
    pass


def _check_finite(fields: Sequence, what: str) -> None:
    if any(isinstance(v, float) and not math.isfinite(v) for v in fields):
        raise _NonFinite(f"{what} carries a NaN or infinity")


def _payload_from(kind: Kind, data: bytes, version: int) -> Payload:
    m, t, j = N_MOTORS, N_TORQUES, N_JOINTS
    formats = FORMATS[version]
    f = formats[kind].unpack_from(data, HEADER.size)
    _check_finite(f, kind.name)
    if kind == Kind.HELLO:
        return Hello(step_s=f[0], noise_seed=f[1], tau_noise_scale=f[2], friction_scale=f[3],
                     backlash_scale=f[4], stiffness_scale=f[5], theta0_rad=tuple(f[6:6 + m]), nonce=f[6 + m])
    if kind == Kind.WELCOME:
        if version == VERSION:
            return Welcome(nonce_a=f[0], nonce_r=f[1])
        return Welcome(nonce_a=f[0], nonce_r=f[1], tick_ns=f[2], refuse_reason=f[3], boot_id=f[4])
    if kind == Kind.RESTART:
        return Restart(boot_id=f[0], seen_seq=f[1])
    if kind == Kind.COMMAND:
        cmd_step, t_s, n, brake = f
        if brake <= 0:
            raise _NonFinite(f"brake_decel {brake!r} is not > 0")
        points = []
        for i in range(n):
            v = POINT.unpack_from(data, HEADER.size + formats[kind].size + i * POINT.size)
            _check_finite(v, f"point {i}")
            points.append(Point(theta_rad=tuple(v[:m]), theta_dot_rad_s=tuple(v[m:])))
        return Command(cmd_step=cmd_step, t_s=t_s, brake_decel=brake, points=tuple(points))
    if kind == Kind.STATE:
        i = 4
        theta, theta_dot = tuple(f[i:i + m]), tuple(f[i + m:i + 2 * m])
        i += 2 * m
        tau, q, tip = tuple(f[i:i + t]), tuple(f[i + t:i + t + j]), tuple(f[i + t + j:i + t + j + N_TIP])
        i += t + j + N_TIP
        tail = {}
        if version == VERSION_3:
            tail = dict(sample_lag_ns=f[i + 4], missed_commands=f[i + 5], interp_clamps=f[i + 6], missed_ticks=f[i + 7])
        return State(cmd_seq=f[0], cmd_stamp_ns=f[1], tick=f[2], t_s=f[3], theta_rad=theta, theta_dot_rad_s=theta_dot,
                     tau_mnm=tau, q_rad=q, tip_m=tip, rejected=f[i], clamped=f[i + 1], applied_step=f[i + 2],
                     applied_point=f[i + 3], **tail)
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
