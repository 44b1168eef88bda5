"""The HIL wire format, versions 2 and 3: exact layout, round trips, the tag, the version check
both ways, and a decoder that refuses every malformed or unauthenticated datagram."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.hil import keys
from cosim.hil import protocol as P
from plant_models.contract import PLAN_POINTS

KEY = bytes(range(32))
NONCE = bytes(range(100, 116))
HELLO = P.Hello(step_s=0.01, noise_seed=7, tau_noise_scale=1.0, friction_scale=0.5, backlash_scale=0.0,
                stiffness_scale=2.0, theta0_rad=(0.0, 3.6, -1.0, 40.5, 0.25), nonce=NONCE)
WELCOME = P.Welcome(nonce_a=NONCE, nonce_r=bytes(range(200, 216)))
POINTS = tuple(P.Point(theta_rad=(1.0 + j, 2.0, 3.0, 4.0, 5.0), theta_dot_rad_s=(-1.0, -2.0, 0.0, 0.5, 9.0 - j))
               for j in range(PLAN_POINTS))
COMMAND = P.Command(cmd_step=41, t_s=0.41, brake_decel=100.0, points=POINTS)
SHORT_COMMAND = P.Command(cmd_step=41, t_s=0.41, brake_decel=100.0, points=POINTS[:3])
STATE = P.State(cmd_seq=40, cmd_stamp_ns=123_456_789, tick=39, t_s=0.39, theta_rad=(1.0, 2.0, 3.0, 4.0, 5.0),
                theta_dot_rad_s=(0.1,) * 5, tau_mnm=(0.2, -0.3, 0.4, -0.5, 0.6, -0.7), q_rad=(0.01,) * 8,
                tip_m=(0.015, 0.0, 0.0514), rejected=2, clamped=3, applied_step=38, applied_point=12)
ALL = [HELLO, WELCOME, COMMAND, SHORT_COMMAND, STATE, P.Bye()]
WELCOME_V3 = P.Welcome(nonce_a=NONCE, nonce_r=bytes(range(200, 216)), tick_ns=4_000_000, refuse_reason=0,
                       boot_id=bytes(range(1, 9)))
STATE_V3 = P.State(**{**STATE.__dict__, "sample_lag_ns": 2_000_000, "missed_commands": 11, "interp_clamps": 12,
                      "missed_ticks": 0xFFFFFFFF})
RESTART = P.Restart(boot_id=bytes(range(50, 58)), seen_seq=0x0A0B0C0D)
ALL_V3 = [HELLO, WELCOME_V3, COMMAND, SHORT_COMMAND, STATE_V3, P.Bye(), RESTART]
#: (version, payload) for every kind of both versions.
BOTH = [(2, p) for p in ALL] + [(3, p) for p in ALL_V3]


def _header(kind: P.Kind, **kw) -> P.Header:
    return P.Header(kind=kind, session=kw.get("session", 0xDEADBEEF), seq=kw.get("seq", 5),
                    stamp_ns=kw.get("stamp_ns", 2**40 + 3), flags=kw.get("flags", P.Flag.NONE),
                    version=kw.get("version", 2))


def _datagram(payload, key: bytes = KEY, version: int = 2) -> bytes:
    return P.encode(_header(P.KIND_OF[type(payload)], version=version), payload, key)


def _name(item) -> str:
    version, payload = item if isinstance(item, tuple) else (2, item)
    return f"v{version}-{type(payload).__name__}{len(getattr(payload, 'points', ()))}"


def _key(_header) -> bytes:
    return KEY


def _retag(body: bytes, key: bytes = KEY) -> bytes:
    return body + keys.tag(key, body)


@pytest.mark.parametrize("version, payload", BOTH, ids=[_name(b) for b in BOTH])
def test_every_kind_round_trips_exactly_in_both_versions(version, payload):
    header = _header(P.KIND_OF[type(payload)], flags=P.Flag.TRUTH_VALID | P.Flag.HOLDING | P.Flag.RESUME,
                     version=version)
    data = P.encode(header, payload, KEY)
    assert data[4] == version
    for versions in ((version,), (2, 3)):
        message = P.decode(data, _key, versions=versions)
        assert message.header == header and message.header.version == version
        assert message.payload == payload


def test_v2_callers_that_name_no_version_get_v2_exactly():
    header = P.Header(kind=P.Kind.STATE, session=1, seq=2, stamp_ns=3)
    assert header.version == 2
    data = P.encode(header, STATE, KEY)
    assert data[4] == 2 and len(data) == 296
    assert P.decode(data, _key).header.version == 2
    with pytest.raises(P.ProtocolError) as err:  # and a v3 datagram is not theirs
        P.decode(_datagram(STATE_V3, version=3), _key)
    assert err.value.reason == P.DropReason.BAD_VERSION and err.value.version == 3


@pytest.mark.parametrize("payload", [HELLO, WELCOME_V3, SHORT_COMMAND, STATE_V3, P.Bye(), RESTART],
                         ids=lambda p: type(p).__name__)
def test_a_v2_side_drops_v3_and_a_v3_side_drops_v2_as_bad_version(payload):
    v3 = _datagram(payload, version=3)
    with pytest.raises(P.ProtocolError) as err:
        P.decode(v3, _key, versions=(2,))
    assert err.value.reason == P.DropReason.BAD_VERSION and err.value.version == 3
    if isinstance(payload, P.Restart):
        return  # no v2 RESTART exists
    v2_payload = {P.Welcome: WELCOME, P.State: STATE}.get(type(payload), payload)
    with pytest.raises(P.ProtocolError) as err:
        P.decode(_datagram(v2_payload, version=2), _key, versions=(3,))
    assert err.value.reason == P.DropReason.BAD_VERSION and err.value.version == 2
    assert err.value.reason not in P.AUTH_REASONS  # a peer of the other version, not an attack
    for versions in ((2,), (3,), (2, 3)):  # version 1 stays v1_datagram (auth) whatever this side speaks
        with pytest.raises(P.ProtocolError) as err:
            P.decode(_retag(v3[:4] + b"\x01" + v3[5:-16]), _key, versions=versions)
        assert err.value.reason == P.DropReason.VERSION_1 and err.value.reason in P.AUTH_REASONS


def test_the_restart_kind_code_is_unknown_in_v2_and_a_kind_sent_the_wrong_way_is_an_auth_drop():
    restart_v3 = _datagram(RESTART, version=3)
    as_v2 = _retag(restart_v3[:4] + b"\x02" + restart_v3[5:-16])
    with pytest.raises(P.ProtocolError) as err:
        P.decode(as_v2, _key, versions=(2, 3))
    assert err.value.reason == P.DropReason.BAD_KIND  # kind 6 does not exist in v2
    assert P.DropReason.WRONG_DIRECTION in P.AUTH_REASONS and P.DropReason.BAD_KIND not in P.AUTH_REASONS
    robot_receives = (P.Kind.HELLO, P.Kind.COMMAND, P.Kind.BYE)
    adapter_receives = (P.Kind.STATE, P.Kind.WELCOME, P.Kind.RESTART)
    for version, payload in BOTH:
        kind = P.KIND_OF[type(payload)]
        data = _datagram(payload, version=version)
        wrong = adapter_receives if kind in robot_receives else robot_receives
        with pytest.raises(P.ProtocolError) as err:
            P.decode(data, _key, accept=wrong, versions=(2, 3))
        assert err.value.reason == P.DropReason.WRONG_DIRECTION, (version, kind)
        right = robot_receives if kind in robot_receives else adapter_receives
        assert P.decode(data, _key, accept=right, versions=(2, 3)).payload == payload
    for code in (0, 7, 9, 255):  # unknown codes stay bad_kind in both versions
        for version in (2, 3):
            data = _datagram(P.Bye(), version=version)
            with pytest.raises(P.ProtocolError) as err:
                P.decode(_retag(data[:5] + bytes([code]) + data[6:-16]), _key, versions=(2, 3))
            assert err.value.reason == P.DropReason.BAD_KIND, (code, version)


def test_sizes_and_offsets_are_the_documented_little_endian_layout():
    # docs/hil-protocol.md: header 24 bytes, tag 16; payloads 100 / 32 / 24 + 80 n / 256 / 0 bytes.
    assert P.SIZES == {P.Kind.HELLO: 140, P.Kind.WELCOME: 72, P.Kind.COMMAND: 1424, P.Kind.STATE: 296,
                       P.Kind.BYE: 40}
    assert P.size_of(P.Kind.COMMAND, 1) == 144
    data = P.encode(_header(P.Kind.COMMAND, seq=0x01020304, stamp_ns=0x1122334455667788, flags=P.Flag.HOLD),
                    SHORT_COMMAND, KEY)
    assert len(data) == 24 + 24 + 3 * 80 + 16
    assert data[0:4] == b"MIHL" and data[4] == 2 and data[5] == 2
    assert data[6:8] == b"\x01\x00"                          # flags, little-endian
    assert data[8:12] == (0xDEADBEEF).to_bytes(4, "little")  # session
    assert data[12:16] == bytes([4, 3, 2, 1])                # seq
    assert data[16:24] == (0x1122334455667788).to_bytes(8, "little")
    assert struct.unpack_from("<IdId", data, 24) == (41, 0.41, 3, 100.0)  # cmd_step, t_s, n_points, brake_decel
    assert struct.unpack_from("<5d5d", data, 48) == POINTS[0].theta_rad + POINTS[0].theta_dot_rad_s
    assert struct.unpack_from("<5d", data, 48 + 2 * 80) == POINTS[2].theta_rad
    assert data[-16:] == keys.tag(KEY, data[:-16])
    state = P.encode(_header(P.Kind.STATE), STATE, KEY)
    assert struct.unpack_from("<IQId", state, 24) == (40, 123_456_789, 39, 0.39)
    assert struct.unpack_from("<IIiI", state, 24 + 24 + 27 * 8) == (2, 3, 38, 12)  # after 27 doubles
    hello = P.encode(_header(P.Kind.HELLO), HELLO, KEY)
    assert hello[24 + 84:24 + 100] == NONCE
    assert P.encode(_header(P.Kind.WELCOME), WELCOME, KEY)[24:56] == WELCOME.nonce_a + WELCOME.nonce_r


def test_v3_sizes_and_offsets_are_the_designed_layout():
    # v3: HELLO 140, WELCOME 24 + 48 + 16 = 88, STATE 296 + 16 = 312, RESTART 24 + 12 + 16 = 52,
    # COMMAND 64 + 80 n, BYE 40.
    assert P.SIZES_V3 == {P.Kind.HELLO: 140, P.Kind.WELCOME: 88, P.Kind.COMMAND: 64 + 80 * PLAN_POINTS,
                          P.Kind.STATE: 312, P.Kind.BYE: 40, P.Kind.RESTART: 52}
    for n in (1, 2, PLAN_POINTS):
        assert P.size_of(P.Kind.COMMAND, n, version=3) == 64 + 80 * n
        assert len(P.encode(_header(P.Kind.COMMAND, version=3),
                            P.Command(cmd_step=1, t_s=0.01, brake_decel=1.0, points=POINTS[:n]), KEY)) == 64 + 80 * n
    for version, payload in BOTH:
        kind = P.KIND_OF[type(payload)]
        n = len(getattr(payload, "points", ())) or PLAN_POINTS
        assert len(_datagram(payload, version=version)) == P.size_of(kind, n, version=version)
    welcome = P.encode(_header(P.Kind.WELCOME, version=3, flags=P.Flag.REFUSED),
                       P.Welcome(**{**WELCOME_V3.__dict__, "refuse_reason": 2}), KEY)
    assert welcome[4] == 3 and welcome[5] == 5 and welcome[6:8] == b"\x20\x00"  # REFUSED is bit 5
    assert welcome[24:56] == WELCOME_V3.nonce_a + WELCOME_V3.nonce_r
    assert struct.unpack_from("<II8s", welcome, 56) == (4_000_000, 2, bytes(range(1, 9)))
    state = P.encode(_header(P.Kind.STATE, version=3), STATE_V3, KEY)
    assert state[:296 - 16] == P.encode(_header(P.Kind.STATE, version=3), STATE, KEY)[:280]  # v2's fields first
    assert struct.unpack_from("<IIiI", state, 24 + 24 + 27 * 8) == (2, 3, 38, 12)
    assert struct.unpack_from("<IIII", state, 280) == (2_000_000, 11, 12, 0xFFFFFFFF)
    restart = P.encode(_header(P.Kind.RESTART, version=3, seq=1), RESTART, keys.hello_key(KEY, version=3))
    assert restart[5] == 6 and struct.unpack_from("<8sI", restart, 24) == (bytes(range(50, 58)), 0x0A0B0C0D)
    hello = P.encode(_header(P.Kind.HELLO, version=3, flags=P.Flag.RESUME), HELLO, KEY)
    assert hello[6:8] == b"\x10\x00" and hello[8:-16] == P.encode(_header(P.Kind.HELLO), HELLO, KEY)[8:-16]
    assert P.Kind.RESTART in P.HELLO_KEYED  # tagged with the hello key, like HELLO and WELCOME


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:-1], P.DropReason.TRUNCATED),
    (lambda d: d + b"\0", P.DropReason.TRUNCATED),
    (lambda d: d[:10], P.DropReason.TRUNCATED),
    (lambda d: d[:30], P.DropReason.TRUNCATED),
    (lambda d: b"XIHL" + d[4:], P.DropReason.BAD_MAGIC),
    (lambda d: _retag(d[:4] + bytes([5 - d[4]]) + d[5:-16]), P.DropReason.BAD_VERSION),  # the other version
    (lambda d: _retag(d[:4] + b"\x04" + d[5:-16]), P.DropReason.BAD_VERSION),
    (lambda d: _retag(d[:4] + b"\x01" + d[5:-16]), P.DropReason.VERSION_1),
    (lambda d: _retag(d[:5] + b"\x09" + d[6:-16]), P.DropReason.BAD_KIND),
    (lambda d: _retag(d[:36] + struct.pack("<I", PLAN_POINTS + 1) + d[40:-16]), P.DropReason.BAD_POINTS),
    (lambda d: _retag(d[:36] + struct.pack("<I", 0) + d[40:-16]), P.DropReason.BAD_POINTS),
    (lambda d: _retag(d[:36] + struct.pack("<I", 2) + d[40:-16]), P.DropReason.TRUNCATED),  # size != 2 points
    (lambda d: d[:60] + bytes([d[60] ^ 0x10]) + d[61:], P.DropReason.BAD_TAG),
    (lambda d: d[:-16] + bytes(16), P.DropReason.BAD_TAG),
    (lambda d: _retag(d[:-16], key=bytes(32)), P.DropReason.BAD_TAG),  # another key
    (lambda d: _retag(d[:48] + struct.pack("<d", math.nan) + d[56:-16]), P.DropReason.NON_FINITE),
    (lambda d: _retag(d[:40] + struct.pack("<d", -math.inf) + d[48:-16]), P.DropReason.NON_FINITE),
    (lambda d: _retag(d[:40] + struct.pack("<d", 0.0) + d[48:-16]), P.DropReason.NON_FINITE),  # brake_decel 0
])
@pytest.mark.parametrize("version", [2, 3])
def test_malformed_datagrams_are_refused_with_their_reason(mutate, reason, version):
    with pytest.raises(P.ProtocolError) as err:
        P.decode(mutate(_datagram(SHORT_COMMAND, version=version)), _key, versions=(version,))
    assert err.value.reason == reason


def test_no_key_for_the_session_and_kinds_this_side_does_not_receive_are_refused():
    with pytest.raises(P.ProtocolError) as err:
        P.decode(_datagram(COMMAND), lambda h: None)
    assert err.value.reason == P.DropReason.UNKNOWN_SESSION and err.value.header.session == 0xDEADBEEF
    with pytest.raises(P.ProtocolError) as err:
        P.decode(_datagram(COMMAND), _key, accept=(P.Kind.STATE,))
    assert err.value.reason == P.DropReason.WRONG_DIRECTION
    assert P.decode(_datagram(STATE), _key, accept=(P.Kind.STATE,)).payload == STATE


@pytest.mark.parametrize("payload, header, match", [
    (COMMAND, _header(P.Kind.STATE), "expected COMMAND"),
    (P.Command(cmd_step=1, t_s=0.0, brake_decel=1.0, points=(P.Point(theta_rad=(1.0,) * 4,
                                                                        theta_dot_rad_s=(0.0,) * 5),)),
     _header(P.Kind.COMMAND), r"points\[0\].theta_rad: expected 5 values, got 4"),
    (P.Command(cmd_step=1, t_s=0.0, brake_decel=1.0, points=(P.Point(theta_rad=(math.nan,) * 5,
                                                                        theta_dot_rad_s=(0.0,) * 5),)),
     _header(P.Kind.COMMAND), "expected finite numbers"),
    (P.Command(cmd_step=1, t_s=0.0, brake_decel=1.0, points=()), _header(P.Kind.COMMAND), f"expected 1..{PLAN_POINTS} points"),
    (P.Command(cmd_step=1, t_s=0.0, brake_decel=1.0, points=POINTS + POINTS[:1]), _header(P.Kind.COMMAND),
     f"expected 1..{PLAN_POINTS} points, got {PLAN_POINTS + 1}"),
    (P.Command(cmd_step=1, t_s=0.0, brake_decel=-1.0, points=POINTS), _header(P.Kind.COMMAND),
     "brake_decel: expected a finite deceleration > 0"),
    (COMMAND, _header(P.Kind.COMMAND, seq=2**32), "header.seq: expected 0..4294967295"),
    (P.Command(cmd_step=-1, t_s=0.0, brake_decel=1.0, points=POINTS), _header(P.Kind.COMMAND), "out of range"),
    (P.Hello(**{**HELLO.__dict__, "nonce": b"short"}), _header(P.Kind.HELLO), "nonce: expected 16 bytes"),
    (RESTART, _header(P.Kind.RESTART), "the RESTART kind does not exist in version 2"),
    (WELCOME_V3, _header(P.Kind.WELCOME), "Welcome.tick_ns: version 2 does not carry it"),
    (STATE_V3, _header(P.Kind.STATE), "State.sample_lag_ns: version 2 does not carry it"),
    (P.Restart(boot_id=b"1234567", seen_seq=1), _header(P.Kind.RESTART, version=3), "boot_id: expected 8 bytes"),
    (P.Welcome(**{**WELCOME_V3.__dict__, "boot_id": b""}), _header(P.Kind.WELCOME, version=3),
     "boot_id: expected 8 bytes"),
    (P.Restart(boot_id=bytes(8), seen_seq=-1), _header(P.Kind.RESTART, version=3), "out of range"),
    (P.State(**{**STATE.__dict__, "missed_ticks": 2**32}), _header(P.Kind.STATE, version=3), "out of range"),
    (P.Bye(), _header(P.Kind.BYE, version=256), r"header.version: expected 0..255"),
    (RESTART, _header(P.Kind.RESTART, version=4), "the RESTART kind does not exist in version 2"),
])
def test_encode_refuses_what_the_receiver_would_drop(payload, header, match):
    with pytest.raises(ValueError, match=match):
        P.encode(header, payload, KEY)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=1000), st.sampled_from([(2,), (3,), (2, 3)]))
def test_random_bytes_never_raise_anything_but_protocol_error(data, versions):
    try:
        P.decode(data, _key, versions=versions)
    except P.ProtocolError as exc:
        assert isinstance(exc.reason, P.DropReason)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([2, 3]), st.sampled_from(list(P.Kind)), st.binary(max_size=1500))
def test_a_valid_header_on_random_bytes_never_raises_anything_else(version, kind, rest):
    data = struct.pack("<4sBBHIIQ", b"MIHL", version, int(kind), 0, 1, 1, 1) + rest
    try:
        P.decode(data, _key, versions=(2, 3))
    except P.ProtocolError as exc:
        assert isinstance(exc.reason, P.DropReason)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(BOTH), st.data())
def test_a_flipped_bit_anywhere_is_refused_in_both_versions(item, data):
    version, payload = item
    datagram = bytearray(_datagram(payload, version=version))
    bit = data.draw(st.integers(0, len(datagram) * 8 - 1))
    datagram[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(P.ProtocolError):  # even by a side that speaks both (a flip 2 <-> 3 of the version byte)
        P.decode(bytes(datagram), _key, versions=(2, 3))  # the tag covers every byte; header bytes may fail earlier


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(BOTH), st.binary(min_size=1, max_size=40), st.integers(0, 2000))
def test_random_prefixes_suffixes_and_splices_never_raise_anything_else(item, junk, where):
    version, payload = item
    good = _datagram(payload, version=version)
    for data in (junk + good, good + junk, good[:where] + junk + good[where:]):
        try:
            P.decode(data, _key, versions=(2, 3))
        except P.ProtocolError:
            pass


def test_the_braking_law_of_the_design():
    theta, v = P.brake_step((1.0, 0.0, -2.0), (0.5, -3.0, 0.05), 10.0, 0.01)
    # motor 0: a = -10 (clip of -50): v' = 0.4; motor 1: a = +10: v' = -2.9; motor 2: a = -5 stops exactly.
    assert v == pytest.approx((0.4, -2.9, 0.0)) and v[2] == 0.0
    assert theta == pytest.approx((1.0 + 0.005 - 0.0005, -0.03 + 0.0005, -2.0 + 0.0005 - 0.00025))
