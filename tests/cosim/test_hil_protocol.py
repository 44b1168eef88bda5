"""The HIL wire format: exact layout, round trips, and a decoder that refuses every malformed datagram."""

from __future__ import annotations

import math
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim import hil_protocol as P

HELLO = P.Hello(step_s=0.01, noise_seed=7, tau_noise_scale=1.0, friction_scale=0.5, backlash_scale=0.0,
                stiffness_scale=2.0, theta0_rad=(0.0, 3.6, -1.0, 40.5, 0.25))
COMMAND = P.Command(step=41, t_s=0.41, theta_cmd_rad=(1.0, 2.0, 3.0, 4.0, 5.0),
                    theta_dot_cmd_rad_s=(-1.0, -2.0, 0.0, 0.5, 9.0))
STATE = P.State(cmd_seq=40, cmd_stamp_ns=123_456_789, tick=39, t_s=0.39, theta_rad=(1.0, 2.0, 3.0, 4.0, 5.0),
                theta_dot_rad_s=(0.1,) * 5, tau_mnm=(0.2, -0.3, 0.4, -0.5, 0.6, -0.7), q_rad=(0.01,) * 8,
                tip_m=(0.015, 0.0, 0.0514), rejected=2, clamped=3)


def _header(kind: P.Kind, **kw) -> P.Header:
    return P.Header(kind=kind, session=kw.get("session", 0xDEADBEEF), seq=kw.get("seq", 5),
                    stamp_ns=kw.get("stamp_ns", 2**40 + 3), flags=kw.get("flags", P.Flag.NONE))


def _datagram(payload) -> bytes:
    return P.encode(_header(P._KIND_OF[type(payload)]), payload)


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize("payload", [HELLO, COMMAND, STATE, P.Bye()], ids=lambda p: type(p).__name__)
def test_every_kind_round_trips_exactly(payload):
    header = _header(P._KIND_OF[type(payload)], flags=P.Flag.TRUTH_VALID | P.Flag.HOLDING)
    message = P.decode(P.encode(header, payload))
    assert message.header == header
    assert message.payload == payload


def test_sizes_and_offsets_are_the_documented_little_endian_layout():
    # docs/hil-protocol.md: header 24 bytes, CRC 4; payloads 84 / 92 / 248 / 0 bytes.
    assert P.SIZES == {P.Kind.HELLO: 112, P.Kind.COMMAND: 120, P.Kind.STATE: 276, P.Kind.BYE: 28}
    data = P.encode(_header(P.Kind.COMMAND, seq=0x01020304, stamp_ns=0x1122334455667788, flags=P.Flag.HOLD),
                    COMMAND)
    assert data[0:4] == b"MIHL" and data[4] == 1 and data[5] == 2
    assert data[6:8] == b"\x01\x00"                          # flags, little-endian
    assert data[8:12] == (0xDEADBEEF).to_bytes(4, "little")  # session
    assert data[12:16] == bytes([4, 3, 2, 1])                # seq
    assert data[16:24] == (0x1122334455667788).to_bytes(8, "little")
    assert struct.unpack_from("<I", data, 24)[0] == 41       # step
    assert struct.unpack_from("<d", data, 28)[0] == 0.41     # t_s
    assert struct.unpack_from("<5d", data, 36) == COMMAND.theta_cmd_rad
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])
    state = P.encode(_header(P.Kind.STATE), STATE)
    assert struct.unpack_from("<IQId", state, 24) == (40, 123_456_789, 39, 0.39)
    assert struct.unpack_from("<II", state, 24 + 24 + 27 * 8) == (2, 3)  # rejected, clamped after 27 doubles


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:-1], P.DropReason.TRUNCATED),
    (lambda d: d + b"\0", P.DropReason.TRUNCATED),
    (lambda d: d[:10], P.DropReason.TRUNCATED),
    (lambda d: b"XIHL" + d[4:], P.DropReason.BAD_MAGIC),
    (lambda d: _with_crc(d[:4] + b"\x02" + d[5:-4]), P.DropReason.BAD_VERSION),
    (lambda d: _with_crc(d[:5] + b"\x09" + d[6:-4]), P.DropReason.BAD_KIND),
    (lambda d: d[:40] + bytes([d[40] ^ 0x10]) + d[41:], P.DropReason.BAD_CHECKSUM),
    (lambda d: d[:-4] + bytes(4), P.DropReason.BAD_CHECKSUM),
    (lambda d: _with_crc(d[:36] + struct.pack("<d", math.nan) + d[44:-4]), P.DropReason.NON_FINITE),
    (lambda d: _with_crc(d[:36] + struct.pack("<d", -math.inf) + d[44:-4]), P.DropReason.NON_FINITE),
])
def test_malformed_datagrams_are_refused_with_their_reason(mutate, reason):
    with pytest.raises(P.ProtocolError) as err:
        P.decode(mutate(_datagram(COMMAND)))
    assert err.value.reason == reason


def test_a_kind_this_side_does_not_receive_is_refused():
    with pytest.raises(P.ProtocolError) as err:
        P.decode(_datagram(COMMAND), accept=(P.Kind.STATE,))
    assert err.value.reason == P.DropReason.BAD_KIND
    assert P.decode(_datagram(STATE), accept=(P.Kind.STATE,)).payload == STATE


@pytest.mark.parametrize("payload, header, match", [
    (COMMAND, _header(P.Kind.STATE), "expected COMMAND"),
    (P.Command(step=1, t_s=0.0, theta_cmd_rad=(1.0,) * 4, theta_dot_cmd_rad_s=(0.0,) * 5), _header(P.Kind.COMMAND),
     "theta_cmd_rad: expected 5 values, got 4"),
    (P.Command(step=1, t_s=0.0, theta_cmd_rad=(math.nan,) * 5, theta_dot_cmd_rad_s=(0.0,) * 5),
     _header(P.Kind.COMMAND), "expected finite numbers"),
    (COMMAND, _header(P.Kind.COMMAND, seq=2**32), "header.seq: expected 0..4294967295"),
    (P.Command(step=-1, t_s=0.0, theta_cmd_rad=(0.0,) * 5, theta_dot_cmd_rad_s=(0.0,) * 5), _header(P.Kind.COMMAND),
     "out of range"),
])
def test_encode_refuses_what_the_receiver_would_drop(payload, header, match):
    with pytest.raises(ValueError, match=match):
        P.encode(header, payload)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_never_raise_anything_but_protocol_error(data):
    try:
        P.decode(data)
    except P.ProtocolError as exc:
        assert isinstance(exc.reason, P.DropReason)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([HELLO, COMMAND, STATE]),
       st.dictionaries(st.integers(0, P.SIZES[P.Kind.HELLO] - 1), st.integers(1, 255), min_size=1, max_size=4))
def test_corrupted_valid_datagrams_are_caught_by_the_checksum_or_another_check(payload, flips):
    data = bytearray(_datagram(payload))
    for pos, xor in flips.items():  # distinct bytes: the flips cannot cancel
        data[pos] ^= xor
    with pytest.raises(P.ProtocolError):
        P.decode(bytes(data))  # CRC-32 detects every burst of up to 32 bits, and these flips do not cancel
