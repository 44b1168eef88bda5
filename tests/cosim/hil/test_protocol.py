"""The HIL wire format v2: exact layout, round trips, the tag, and a decoder that refuses every
malformed or unauthenticated datagram."""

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


def _header(kind: P.Kind, **kw) -> P.Header:
    return P.Header(kind=kind, session=kw.get("session", 0xDEADBEEF), seq=kw.get("seq", 5),
                    stamp_ns=kw.get("stamp_ns", 2**40 + 3), flags=kw.get("flags", P.Flag.NONE))


def _datagram(payload, key: bytes = KEY) -> bytes:
    return P.encode(_header(P.KIND_OF[type(payload)]), payload, key)


def _key(_header) -> bytes:
    return KEY


def _retag(body: bytes, key: bytes = KEY) -> bytes:
    return body + keys.tag(key, body)


@pytest.mark.parametrize("payload", ALL, ids=lambda p: type(p).__name__ + str(len(getattr(p, "points", ()))))
def test_every_kind_round_trips_exactly(payload):
    header = _header(P.KIND_OF[type(payload)], flags=P.Flag.TRUTH_VALID | P.Flag.HOLDING)
    message = P.decode(P.encode(header, payload, KEY), _key)
    assert message.header == header
    assert message.payload == payload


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


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:-1], P.DropReason.TRUNCATED),
    (lambda d: d + b"\0", P.DropReason.TRUNCATED),
    (lambda d: d[:10], P.DropReason.TRUNCATED),
    (lambda d: d[:30], P.DropReason.TRUNCATED),
    (lambda d: b"XIHL" + d[4:], P.DropReason.BAD_MAGIC),
    (lambda d: _retag(d[:4] + b"\x03" + d[5:-16]), P.DropReason.BAD_VERSION),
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
def test_malformed_datagrams_are_refused_with_their_reason(mutate, reason):
    with pytest.raises(P.ProtocolError) as err:
        P.decode(mutate(_datagram(SHORT_COMMAND)), _key)
    assert err.value.reason == reason


def test_no_key_for_the_session_and_kinds_this_side_does_not_receive_are_refused():
    with pytest.raises(P.ProtocolError) as err:
        P.decode(_datagram(COMMAND), lambda h: None)
    assert err.value.reason == P.DropReason.UNKNOWN_SESSION and err.value.header.session == 0xDEADBEEF
    with pytest.raises(P.ProtocolError) as err:
        P.decode(_datagram(COMMAND), _key, accept=(P.Kind.STATE,))
    assert err.value.reason == P.DropReason.BAD_KIND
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
])
def test_encode_refuses_what_the_receiver_would_drop(payload, header, match):
    with pytest.raises(ValueError, match=match):
        P.encode(header, payload, KEY)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=1000))
def test_random_bytes_never_raise_anything_but_protocol_error(data):
    try:
        P.decode(data, _key)
    except P.ProtocolError as exc:
        assert isinstance(exc.reason, P.DropReason)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(ALL), st.data())
def test_a_flipped_bit_anywhere_is_refused(payload, data):
    datagram = bytearray(_datagram(payload))
    bit = data.draw(st.integers(0, len(datagram) * 8 - 1))
    datagram[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(P.ProtocolError):
        P.decode(bytes(datagram), _key)  # the tag covers every byte; header bytes may fail earlier


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(ALL), st.binary(min_size=1, max_size=40), st.integers(0, 2000))
def test_random_prefixes_suffixes_and_splices_never_raise_anything_else(payload, junk, where):
    good = _datagram(payload)
    for data in (junk + good, good + junk, good[:where] + junk + good[where:]):
        try:
            P.decode(data, _key)
        except P.ProtocolError:
            pass


def test_the_braking_law_of_the_design():
    theta, v = P.brake_step((1.0, 0.0, -2.0), (0.5, -3.0, 0.05), 10.0, 0.01)
    # motor 0: a = -10 (clip of -50): v' = 0.4; motor 1: a = +10: v' = -2.9; motor 2: a = -5 stops exactly.
    assert v == pytest.approx((0.4, -2.9, 0.0)) and v[2] == 0.0
    assert theta == pytest.approx((1.0 + 0.005 - 0.0005, -0.03 + 0.0005, -2.0 + 0.0005 - 0.00025))
