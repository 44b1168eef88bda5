"""The C robot-driver library (cosim/hil/driver_c): built with the system compiler and driven
through ctypes on a clock the test passes in, checked against the Python protocol (bytes, keys,
drop reasons, the braking law), against RFC 4231 and Python's hmac, and for its motion (the
interpolation law, one STATE per plan step, missed commands and ticks, braking at start); then
hil_robot_sim, the UDP host program around it, end to end against a Python client."""

from __future__ import annotations

import collections
import ctypes as C
import hashlib
import hmac
import json
import math
import os
import random
import signal
import socket
import struct
import subprocess
import time

import pytest

from cosim.hil import keys
from cosim.hil import protocol as P
from cosim.hil.link import HilLink, LinkConfig, LinkStatus
from cosim.hil.robot_session import PlanState, decide_step, move_in_segment, segment_accels, snap_to_target
from driver_c_binding import Driver, Measurement, Message, build, build_fuzzer, compiler, drop_names, load

V3 = 3
STEP_NS = 10_000_000
T_S = 0.01
PSK = bytes(range(1, 33))
ADAPTER = (0x0100007F, 40000)
OTHER = (0x0200007F, 40001)
T0 = 5_000_000_000
THETA0 = (0.1, 3.6, -0.2, 40.5, 0.05)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    if compiler() is None:
        pytest.skip("no C compiler (cc or gcc) on PATH: the C driver cannot be built here")
    lib_path, sim_path = build(tmp_path_factory.mktemp("driver_c"))
    return load(lib_path), sim_path


@pytest.fixture(scope="module")
def lib(built):
    return built[0]


class Adapter:
    """The adapter's side of one v3 session, made from cosim.hil.protocol."""

    def __init__(self, psk: bytes = PSK, session: int | None = None, addr=ADAPTER) -> None:
        self.psk = psk
        self.session = session or random.Random(os.urandom(8)).randrange(1, 2 ** 32)
        self.nonce = os.urandom(16)
        self.addr = addr
        self.seq = 0
        self.hello_key = keys.hello_key(psk, V3)
        self.key: bytes | None = None
        self.welcome: P.Welcome | None = None

    def _header(self, kind, stamp_ns=0, flags=P.Flag.NONE, seq=None):
        if seq is None:
            self.seq += 1
            seq = self.seq
        return P.Header(kind=kind, session=self.session, seq=seq, stamp_ns=stamp_ns, flags=flags, version=V3)

    def hello(self, step_s=T_S, flags=P.Flag.NONE, theta0=THETA0) -> bytes:
        payload = P.Hello(step_s=step_s, noise_seed=3, tau_noise_scale=1.0, friction_scale=1.0, backlash_scale=1.0,
                          stiffness_scale=1.0, theta0_rad=theta0, nonce=self.nonce)
        return P.encode(self._header(P.Kind.HELLO, flags=flags), payload, self.hello_key)

    def command(self, cmd_step, points, brake=100.0, hold=False, stamp_ns=0, seq=None) -> bytes:
        assert self.key is not None
        payload = P.Command(cmd_step=cmd_step, t_s=cmd_step * T_S, brake_decel=brake,
                            points=tuple(P.Point(theta_rad=tuple(th), theta_dot_rad_s=tuple(v)) for th, v in points))
        return P.encode(self._header(P.Kind.COMMAND, stamp_ns, P.Flag.HOLD if hold else P.Flag.NONE, seq),
                        payload, self.key)

    def bye(self) -> bytes:
        return P.encode(self._header(P.Kind.BYE), P.Bye(), self.key)

    def read(self, data: bytes) -> P.Message:
        def key_for(h):
            if h.session != self.session:
                return None
            return self.hello_key if h.kind in P.HELLO_KEYED else self.key
        return P.decode(data, key_for, accept=(P.Kind.STATE, P.Kind.WELCOME, P.Kind.RESTART), versions=(V3,))

    def take_welcome(self, data: bytes) -> P.Welcome:
        m = self.read(data)
        assert m.header.kind == P.Kind.WELCOME
        w = m.payload
        assert w.nonce_a == self.nonce
        if not m.header.flags & P.Flag.REFUSED:
            self.key = keys.session_key(self.psk, self.session, self.nonce, w.nonce_r, V3)
        self.welcome = w
        return w


def hold_point():
    return [((0.0,) * 5, (0.0,) * 5)]


def handshake(d: Driver, now=T0, a: Adapter | None = None, flags=P.Flag.NONE) -> Adapter:
    """HELLO -> WELCOME; the session is pending afterwards (no COMMAND yet)."""
    a = a or Adapter()
    assert d.receive(a.hello(flags=flags), a.addr, now) == -1
    sent = d.take_sent()
    assert len(sent) == 1 and sent[0][1] == a.addr
    a.take_welcome(sent[0][0])
    return a


def states(a: Adapter, sent) -> list[P.Message]:
    out = []
    for data, _ in sent:
        m = a.read(data)
        if m.header.kind == P.Kind.STATE:
            out.append(m)
    return out


# --- HMAC-SHA256 --------------------------------------------------------------------------------

def c_hmac(lib, key: bytes, msg: bytes) -> bytes:
    out = (C.c_uint8 * 32)()
    lib.hil_hmac_sha256(key, len(key), msg, len(msg), out)
    return bytes(out)


RFC4231 = [  # (key, data, HMAC-SHA256), RFC 4231 test cases 1-4, 6, 7 (case 5 is the truncation, below)
    (b"\x0b" * 20, b"Hi There", "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"),
    (b"Jefe", b"what do ya want for nothing?", "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"),
    (b"\xaa" * 20, b"\xdd" * 50, "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe"),
    (bytes(range(1, 26)), b"\xcd" * 50, "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b"),
    (b"\xaa" * 131, b"Test Using Larger Than Block-Size Key - Hash Key First",
     "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"),
    (b"\xaa" * 131, b"This is a test using a larger than block-size key and a larger than block-size data. The key "
                    b"needs to be hashed before being used by the HMAC algorithm.",
     "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"),
]


@pytest.mark.parametrize("key,msg,expected", RFC4231)
def test_hmac_sha256_gives_the_rfc_4231_vectors(lib, key, msg, expected):
    assert c_hmac(lib, key, msg).hex() == expected


def test_hmac_truncated_to_128_bits_gives_rfc_4231_case_5(lib):
    assert c_hmac(lib, b"\x0c" * 20, b"Test With Truncation")[:16].hex() == "a3b6167473100ee06e0c796c2955552b"


def test_hmac_and_sha256_equal_pythons_on_random_inputs(lib):
    rng = random.Random(4231)
    for _ in range(300):
        key = rng.randbytes(rng.randrange(0, 200))
        msg = rng.randbytes(rng.choice([0, 1, 55, 56, 63, 64, 65, rng.randrange(0, 1500)]))
        assert c_hmac(lib, key, msg) == hmac.new(key, msg, hashlib.sha256).digest()
        out = (C.c_uint8 * 32)()
        lib.hil_sha256(msg, len(msg), out)
        assert bytes(out) == hashlib.sha256(msg).digest()


def test_tag_compare_is_equality(lib):
    a = bytes(range(16))
    assert lib.hil_equal_ct(a, a, 16) == 1
    for i in range(16):
        b = bytearray(a)
        b[i] ^= 0x80
        assert lib.hil_equal_ct(a, bytes(b), 16) == 0


def test_keys_equal_pythons_v3_keys_and_the_documented_vector(lib):
    psk = bytes(range(32))
    na, nr = bytes(range(0xA0, 0xB0)), bytes(range(0xB0, 0xC0))
    out = (C.c_uint8 * 32)()
    lib.hil_hello_key(psk, 32, out)
    assert bytes(out) == keys.hello_key(psk, V3)
    assert bytes(out).hex() == "26351e8b1c04d1678f37c1935e9b0de88ead2b367e368fd4f48e0381d6cc2b9e"
    lib.hil_session_key(psk, 32, 0x01020304, na, nr, out)
    assert bytes(out) == keys.session_key(psk, 0x01020304, na, nr, V3)
    assert bytes(out).hex() == "19690c702db2dc09c1eba665268fc96ebf0e58f4125bb13f2a55ab3e35231811"
    lib.hil_hello_key(None, 0, out)
    assert bytes(out) == keys.hello_key(b"", V3)


# --- bytes ---------------------------------------------------------------------------------------

def _rand_vec(rng, n, scale=10.0):
    return tuple(rng.uniform(-scale, scale) for _ in range(n))


def random_messages(rng):
    """(header, payload) pairs of every v3 kind with random contents."""
    def header(kind, flags=0):
        return P.Header(kind=kind, session=rng.randrange(1, 2 ** 32), seq=rng.randrange(2 ** 32),
                        stamp_ns=rng.randrange(2 ** 64), flags=P.Flag(flags), version=V3)
    n = rng.randrange(1, 18)
    yield header(P.Kind.HELLO, 0x10), P.Hello(step_s=0.01, noise_seed=rng.randrange(-2 ** 31, 2 ** 31),
                                              tau_noise_scale=rng.random(), friction_scale=rng.random(),
                                              backlash_scale=rng.random(), stiffness_scale=rng.random(),
                                              theta0_rad=_rand_vec(rng, 5), nonce=rng.randbytes(16))
    yield header(P.Kind.WELCOME, 0x20), P.Welcome(nonce_a=rng.randbytes(16), nonce_r=rng.randbytes(16),
                                                  tick_ns=rng.randrange(2 ** 32), refuse_reason=rng.randrange(4),
                                                  boot_id=rng.randbytes(8))
    yield header(P.Kind.COMMAND, 1), P.Command(
        cmd_step=rng.randrange(2 ** 32), t_s=rng.uniform(0, 1e4), brake_decel=rng.uniform(0.1, 500),
        points=tuple(P.Point(theta_rad=_rand_vec(rng, 5), theta_dot_rad_s=_rand_vec(rng, 5)) for _ in range(n)))
    yield header(P.Kind.STATE, 0x0E), P.State(
        cmd_seq=rng.randrange(2 ** 32), cmd_stamp_ns=rng.randrange(2 ** 64), tick=rng.randrange(2 ** 32),
        t_s=rng.uniform(0, 1e4), theta_rad=_rand_vec(rng, 5), theta_dot_rad_s=_rand_vec(rng, 5),
        tau_mnm=_rand_vec(rng, 6), q_rad=_rand_vec(rng, 8), tip_m=_rand_vec(rng, 3), rejected=rng.randrange(2 ** 32),
        clamped=rng.randrange(2 ** 32), applied_step=rng.randrange(-2 ** 31, 2 ** 31),
        applied_point=rng.randrange(2 ** 32), sample_lag_ns=rng.randrange(2 ** 32),
        missed_commands=rng.randrange(2 ** 32), interp_clamps=rng.randrange(2 ** 32),
        missed_ticks=rng.randrange(2 ** 32))
    yield header(P.Kind.BYE), P.Bye()
    yield header(P.Kind.RESTART), P.Restart(boot_id=rng.randbytes(8), seen_seq=rng.randrange(2 ** 32))


def to_c(header: P.Header, payload) -> Message:
    m = Message()
    h = m.header
    h.version, h.kind, h.flags = header.version, int(header.kind), int(header.flags)
    h.session, h.seq, h.stamp_ns = header.session, header.seq, header.stamp_ns
    u = m.u
    if isinstance(payload, P.Hello):
        x = u.hello
        x.step_s, x.noise_seed = payload.step_s, payload.noise_seed
        x.tau_noise_scale, x.friction_scale = payload.tau_noise_scale, payload.friction_scale
        x.backlash_scale, x.stiffness_scale = payload.backlash_scale, payload.stiffness_scale
        x.theta0_rad[:] = list(payload.theta0_rad)
        x.nonce_a[:] = list(payload.nonce)
    elif isinstance(payload, P.Welcome):
        x = u.welcome
        x.nonce_a[:], x.nonce_r[:] = list(payload.nonce_a), list(payload.nonce_r)
        x.tick_ns, x.refuse_reason, x.boot_id[:] = payload.tick_ns, payload.refuse_reason, list(payload.boot_id)
    elif isinstance(payload, P.Command):
        x = u.command
        x.cmd_step, x.t_s, x.n_points, x.brake_decel = (payload.cmd_step, payload.t_s, len(payload.points),
                                                        payload.brake_decel)
        for j, p in enumerate(payload.points):
            x.points[j].theta_rad[:] = list(p.theta_rad)
            x.points[j].theta_dot_rad_s[:] = list(p.theta_dot_rad_s)
    elif isinstance(payload, P.State):
        x = u.state
        for name in ("cmd_seq", "cmd_stamp_ns", "tick", "t_s", "rejected", "clamped", "applied_step", "applied_point",
                     "sample_lag_ns", "missed_commands", "interp_clamps", "missed_ticks"):
            setattr(x, name, getattr(payload, name))
        for name in ("theta_rad", "theta_dot_rad_s", "tau_mnm", "q_rad", "tip_m"):
            getattr(x, name)[:] = list(getattr(payload, name))
    elif isinstance(payload, P.Restart):
        u.restart.boot_id[:] = list(payload.boot_id)
        u.restart.seen_seq = payload.seen_seq
    return m


def from_c(m: Message):
    """The C message as the Python record of its kind."""
    k, u = P.Kind(m.header.kind), m.u
    if k == P.Kind.HELLO:
        x = u.hello
        return P.Hello(step_s=x.step_s, noise_seed=x.noise_seed, tau_noise_scale=x.tau_noise_scale,
                       friction_scale=x.friction_scale, backlash_scale=x.backlash_scale,
                       stiffness_scale=x.stiffness_scale, theta0_rad=tuple(x.theta0_rad), nonce=bytes(x.nonce_a))
    if k == P.Kind.WELCOME:
        x = u.welcome
        return P.Welcome(nonce_a=bytes(x.nonce_a), nonce_r=bytes(x.nonce_r), tick_ns=x.tick_ns,
                         refuse_reason=x.refuse_reason, boot_id=bytes(x.boot_id))
    if k == P.Kind.COMMAND:
        x = u.command
        return P.Command(cmd_step=x.cmd_step, t_s=x.t_s, brake_decel=x.brake_decel, points=tuple(
            P.Point(theta_rad=tuple(x.points[j].theta_rad), theta_dot_rad_s=tuple(x.points[j].theta_dot_rad_s))
            for j in range(x.n_points)))
    if k == P.Kind.STATE:
        x = u.state
        return P.State(**{name: (tuple(getattr(x, name)) if name in ("theta_rad", "theta_dot_rad_s", "tau_mnm",
                                                                     "q_rad", "tip_m") else getattr(x, name))
                          for name in P.State.__dataclass_fields__})
    if k == P.Kind.RESTART:
        return P.Restart(boot_id=bytes(u.restart.boot_id), seen_seq=u.restart.seen_seq)
    return P.Bye()


ALL_KINDS = sum(1 << int(k) for k in P.Kind)


def test_encode_gives_the_bytes_of_pythons_encode_for_every_kind(lib):
    rng = random.Random(7)
    key = rng.randbytes(32)
    seen = set()
    for _ in range(40):
        for header, payload in random_messages(rng):
            expected = P.encode(header, payload, key)
            buf = (C.c_uint8 * 2048)()
            n = lib.hil_encode(C.byref(to_c(header, payload)), key, buf, 2048)
            assert bytes(buf[:n]) == expected, header.kind
            seen.add(header.kind)
    assert seen == set(P.Kind)


def test_decode_reads_pythons_datagrams_field_for_field(lib):
    rng = random.Random(8)
    key = rng.randbytes(32)
    for _ in range(40):
        for header, payload in random_messages(rng):
            data = P.encode(header, payload, key)
            m = Message()
            assert lib.hil_decode(data, len(data), V3, ALL_KINDS, key, C.byref(m)) == -1
            assert (m.header.kind, m.header.flags, m.header.session, m.header.seq, m.header.stamp_ns) == (
                int(header.kind), int(header.flags), header.session, header.seq, header.stamp_ns)
            assert from_c(m) == payload


def test_sizes_are_the_specs(lib):
    assert [P.size_of(k, 1, V3) for k in P.Kind] == [140, 144, 312, 40, 88, 52]
    rng = random.Random(9)
    key = rng.randbytes(32)
    for header, payload in random_messages(rng):
        buf = (C.c_uint8 * 2048)()
        n = lib.hil_encode(C.byref(to_c(header, payload)), key, buf, 2048)
        assert n == len(P.encode(header, payload, key))


def test_encode_refuses_what_a_receiver_would_drop(lib):
    rng = random.Random(10)
    key = bytes(32)
    header, payload = list(random_messages(rng))[2]
    m = to_c(header, payload)
    m.u.command.brake_decel = 0.0
    assert lib.hil_encode(C.byref(m), key, (C.c_uint8 * 2048)(), 2048) == -1
    m = to_c(header, payload)
    m.u.command.points[0].theta_rad[2] = math.nan
    assert lib.hil_encode(C.byref(m), key, (C.c_uint8 * 2048)(), 2048) == -1
    m = to_c(header, payload)
    assert lib.hil_encode(C.byref(m), key, (C.c_uint8 * 2048)(), 100) == -1  # too small a buffer


def test_decode_never_fails_otherwise_on_random_bytes_and_bit_flips(lib):
    rng = random.Random(11)
    key = rng.randbytes(32)
    m = Message()
    names = drop_names(lib)
    for _ in range(2000):
        data = rng.randbytes(rng.randrange(0, 1500))
        if rng.random() < 0.5 and len(data) >= 6:
            data = b"MIHL\x03" + bytes([rng.randrange(1, 7)]) + data[6:]
        r = lib.hil_decode(data, len(data), V3, ALL_KINDS, key, C.byref(m))
        assert -1 <= r < len(names)
    header, payload = list(random_messages(rng))[3]
    good = P.encode(header, payload, key)
    for bit in range(len(good) * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert lib.hil_decode(bytes(bad), len(bad), V3, ALL_KINDS, key, C.byref(m)) >= 0, bit


def test_a_fuzzed_session_never_breaks_the_driver_under_the_sanitizers(built, tmp_path):
    """Valid, bit-flipped, truncated and random datagrams into a live session, late ticks, resent
    HELLOs: no memory error or undefined behaviour (AddressSanitizer, UBSan where the compiler has
    them), every tick succeeds, the reference stays finite and bounded."""
    exe, sanitized = build_fuzzer(tmp_path)
    for seed in (1, 2, 3):
        done = subprocess.run([str(exe), "10000", str(seed)], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and done.stdout.startswith("ok"), \
            f"sanitizers: {sanitized}\n{done.stdout}{done.stderr}"


# --- the driver's drop reasons ----------------------------------------------------------------------

def fresh_session(lib, psk=PSK, **kw):
    d = Driver(lib, psk=psk, **kw)
    assert d.init_status == 0, d.init_error
    a = handshake(d, T0, Adapter(psk=psk))
    assert d.receive(a.command(0, hold_point(), hold=True), a.addr, T0) == -1
    return d, a


def test_every_drop_reason_is_counted_by_its_name(lib):
    d, a = fresh_session(lib)
    names = drop_names(lib)
    # the protocol's reasons, in its order; before_welcome is the adapter's alone
    assert names == [r.value for r in P.DropReason if r != P.DropReason.BEFORE_WELCOME]
    good = a.command(1, [((0.0,) * 5, (0.0,) * 5)])
    cases = {
        "truncated": [good[:20], good[:-1], good + b"\0"],
        "bad_magic": [b"MIHX" + good[4:]],
        "bad_version": [good[:4] + b"\x02" + good[5:], good[:4] + b"\x09" + good[5:]],
        "v1_datagram": [good[:4] + b"\x01" + good[5:]],
        "bad_kind": [good[:5] + b"\x07" + good[6:], good[:5] + b"\x00" + good[6:]],
        "wrong_direction": [good[:5] + bytes([k]) + good[6:] for k in (3, 5, 6)],
        "bad_points": [good[:36] + struct.pack("<I", n) + good[40:] for n in (0, 18)],
        "bad_tag": [good[:-1] + bytes([good[-1] ^ 1]), good[:50] + bytes([good[50] ^ 4]) + good[51:]],
    }
    # non-finite numbers and a brake_decel <= 0, tagged correctly (protocol.encode refuses to make them)
    raw = bytearray(good[:-16])
    struct.pack_into("<d", raw, 24 + 24 + 8, math.inf)
    cases["non_finite"] = [bytes(raw) + keys.tag(a.key, bytes(raw))]
    raw = bytearray(good[:-16])
    struct.pack_into("<d", raw, 24 + 16, 0.0)
    cases["non_finite"].append(bytes(raw) + keys.tag(a.key, bytes(raw)))
    for reason, datagrams in cases.items():
        for data in datagrams:
            before = d.counters()["dropped"].get(reason, 0)
            assert names[d.receive(data, a.addr, T0)] == reason
            assert d.counters()["dropped"][reason] == before + 1
    # sequence numbers: the same again, an older one, an old one from elsewhere (with a key)
    assert d.receive(good, a.addr, T0) == -1
    assert names[d.receive(good, a.addr, T0)] == "duplicate"
    older = a.command(1, hold_point(), seq=1)
    assert names[d.receive(older, a.addr, T0)] == "late"
    assert names[d.receive(good, OTHER, T0)] == "replayed"
    # a plan older than the newest one, with a new seq
    assert names[d.receive(a.command(0, hold_point()), a.addr, T0)] == "late"
    # a session this driver does not know
    stranger = Adapter(session=a.session ^ 0x5A5A)
    stranger.key = bytes(32)
    assert names[d.receive(stranger.command(0, hold_point()), stranger.addr, T0)] == "unknown_session"
    c = d.counters()
    auth = {r.value for r in P.AUTH_REASONS}
    assert c["auth_dropped"] == sum(v for k, v in c["dropped"].items() if k in auth)
    assert [lib.hil_drop_reason_is_auth(i) for i in range(len(names))] == [int(n in auth) for n in names]


def test_without_a_key_the_address_is_checked(lib):
    d, a = fresh_session(lib, psk=b"")
    names = drop_names(lib)
    assert names[d.receive(a.command(1, hold_point()), OTHER, T0)] == "foreign_address"
    assert d.receive(a.command(2, hold_point()), a.addr, T0) == -1


def test_with_a_key_an_authentic_new_command_from_elsewhere_is_applied_and_counted(lib):
    d, a = fresh_session(lib)
    assert d.receive(a.command(1, [(THETA0, (0.0,) * 5)]), OTHER, T0) == -1
    d.tick(T0, THETA0)
    d.tick(T0 + STEP_NS, THETA0)
    assert d.counters()["foreign_applied"] == 1


def test_another_key_is_a_bad_tag_and_earns_nothing(lib):
    d = Driver(lib, psk=PSK)
    a = Adapter(psk=bytes(32))
    assert drop_names(lib)[d.receive(a.hello(), a.addr, T0)] == "bad_tag"
    assert d.take_sent() == []


# --- handshake, sessions, RESTART ----------------------------------------------------------------

def test_hello_earns_a_welcome_with_tick_and_boot_id_and_a_pending_session(lib):
    d = Driver(lib, psk=PSK, tick_ns=4_000_000)
    a = handshake(d)
    assert a.welcome.tick_ns == 4_000_000 and a.welcome.refuse_reason == 0
    assert a.welcome.boot_id == d.boot_id() and len(set(a.welcome.nonce_r)) > 1
    assert d.session() == 0  # pending: not current before its first COMMAND
    d.tick(T0, THETA0)
    assert d.take_sent() == []  # no STATE of a pending session
    # a resent HELLO: the same WELCOME content, a new seq
    assert d.receive(a.hello(), a.addr, T0 + 1000) == -1
    (data, to), = d.take_sent()
    again = a.read(data)
    assert again.payload == a.welcome and again.header.seq == 2 and to == a.addr
    # the first authentic COMMAND makes it current, answered with STATE tick 0, applied_step -1
    assert d.receive(a.command(0, hold_point(), hold=True), a.addr, T0 + 2000) == -1
    assert d.session() == a.session
    d.tick(T0 + 4_000_000, THETA0)
    (s0,) = states(a, d.take_sent())
    assert (s0.payload.tick, s0.payload.applied_step, s0.payload.cmd_seq) == (0, -1, 0)
    assert s0.header.seq == 3
    assert d.counters()["sessions"] == 1 and d.counters()["pending_sessions"] == 1


def test_boot_id_is_drawn_once_per_instance(lib):
    d1, d2 = Driver(lib, psk=PSK), Driver(lib, psk=PSK)
    assert d1.boot_id() != d2.boot_id()
    w1 = handshake(d1).welcome
    w2 = handshake(d1).welcome
    assert w1.boot_id == w2.boot_id == d1.boot_id()


def test_a_new_handshake_leaves_the_current_session_untouched_until_its_first_command(lib):
    d, a = fresh_session(lib)
    now = T0
    d.tick(now, THETA0)
    before = d.take_sent()
    b = handshake(d, now + 1000)
    for k in range(1, 4):
        d.tick(now + k * STEP_NS, THETA0)
    assert [s.header.session for s in states(a, before + d.take_sent())] == [a.session] * 4
    assert d.receive(b.command(0, hold_point(), hold=True), b.addr, now + 3 * STEP_NS + 1) == -1
    d.tick(now + 4 * STEP_NS, THETA0)
    (s,) = states(b, d.take_sent())
    assert s.payload.tick == 0
    # the old session's datagrams are unknown now; the RESTART they earn carries the same boot id
    # (the old adapter learns that another session took the robot over, not that it restarted)
    assert drop_names(lib)[d.receive(a.command(5, hold_point()), a.addr, now + 5 * STEP_NS)] == "unknown_session"
    (data, to), = d.take_sent()
    notice = a.read(data)
    assert notice.header.kind == P.Kind.RESTART and notice.header.session == a.session and to == a.addr
    assert notice.payload.boot_id == a.welcome.boot_id


def test_a_hello_with_another_step_is_refused_and_busy_or_fault_refuse_too(lib):
    d = Driver(lib, psk=PSK)
    a = Adapter()
    d.receive(a.hello(step_s=0.004), a.addr, T0)
    (data, _), = d.take_sent()
    m = a.read(data)
    assert m.header.flags & P.Flag.REFUSED and m.payload.refuse_reason == P.RefuseReason.STEP_S
    assert lib.hil_driver_set_refusal(d.mem, 2) == 0
    b = Adapter()
    d.receive(b.hello(), b.addr, T0)
    (data, _), = d.take_sent()
    m = b.read(data)
    assert m.header.flags & P.Flag.REFUSED and m.payload.refuse_reason == P.RefuseReason.BUSY
    assert lib.hil_driver_set_refusal(d.mem, 7) == -1
    assert d.counters()["hello_refused"] == 2 and d.counters()["pending_sessions"] == 0


def test_a_command_of_an_unknown_session_earns_a_restart_at_most_every_50_ms(lib):
    d = Driver(lib, psk=PSK)
    a = Adapter()
    a.key = keys.session_key(PSK, a.session, a.nonce, bytes(16), V3)  # a session of a previous driver process
    for i, t in enumerate([0, 10_000_000, 49_000_000, 50_000_000, 60_000_000, 101_000_000]):
        d.receive(a.command(i, hold_point()), a.addr, T0 + t)
    sent = d.take_sent()
    assert len(sent) == 3  # at 0, 50 and 101 ms
    msgs = [a.read(data) for data, _ in sent]
    assert all(m.header.kind == P.Kind.RESTART and m.header.session == a.session for m in msgs)
    assert [m.header.seq for m in msgs] == [1, 2, 3]
    assert [m.payload.seen_seq for m in msgs] == [1, 4, 6]
    assert all(m.payload.boot_id == d.boot_id() for m in msgs) and all(to == a.addr for _, to in sent)
    assert d.counters()["restart_suppressed"] == 3


def test_bye_ends_the_states_but_the_plan_is_followed_and_braked_to_rest(lib):
    d, a = fresh_session(lib)
    d.tick(T0, THETA0, (1.0, 0, 0, 0, 0))  # moving at 1 rad/s: the plan goes on at that speed
    th, v = list(THETA0), [1.0, 0, 0, 0, 0]
    pts = []
    for _ in range(3):
        th = [th[0] + v[0] * T_S] + th[1:]
        pts.append((tuple(th), tuple(v)))
    d.receive(a.command(0, pts), a.addr, T0 + 1)
    refs = []
    for k in range(1, 3):
        refs.append(d.tick(T0 + k * STEP_NS, THETA0)[1])
    d.receive(a.bye(), a.addr, T0 + 2 * STEP_NS + 1)
    assert d.session() == 0
    d.take_sent()
    for k in range(3, 20):
        refs.append(d.tick(T0 + k * STEP_NS, THETA0)[1])
    assert states(a, d.take_sent()) == []
    assert refs[-1].theta_dot_rad_s[0] == 0.0
    # the plan's three points, then braking at 100 rad/s2 from 1 rad/s: 5 mm more, at rest
    assert refs[-1].theta_rad[0] == pytest.approx(THETA0[0] + 0.03 + 0.005, abs=1e-12)


# --- motion ----------------------------------------------------------------------------------------

def test_brake_step_equals_pythons_bit_for_bit(lib):
    rng = random.Random(12)
    for _ in range(2000):
        n = 5
        theta = [rng.uniform(-5, 5) for _ in range(n)]
        v = [rng.choice([0.0, -0.0, 1e-15, rng.uniform(-3, 3), rng.uniform(-1e-3, 1e-3), 0.5, -2.0])
             for _ in range(n)]
        b, dt = rng.choice([100.0, 50.0, rng.uniform(0.1, 400)]), rng.choice([0.01, 0.004, rng.uniform(1e-3, 0.02)])
        et, ev = P.brake_step(theta, v, b, dt)
        ct, cv = (C.c_double * n)(*theta), (C.c_double * n)(*v)
        lib.hil_brake_step(ct, cv, n, b, dt)
        assert [struct.pack("<d", x) for x in ct] == [struct.pack("<d", x) for x in et]
        assert [struct.pack("<d", x) for x in cv] == [struct.pack("<d", x) for x in ev]


def piecewise_plan(rng, theta0, v0, accels):
    """Plan points at the end of each step of constant acceleration accels[k] (per motor); also the
    exact motion as a function of time t (s from the plan's start)."""
    points, th, v = [], list(theta0), list(v0)
    starts = []
    for a in accels:
        starts.append((list(th), list(v), a))
        th = [th[i] + v[i] * T_S + 0.5 * a[i] * T_S * T_S for i in range(5)]
        v = [v[i] + a[i] * T_S for i in range(5)]
        points.append((tuple(th), tuple(v)))

    def exact(t):
        k = min(int(t / T_S + 1e-9), len(accels) - 1)
        th0, v0_, a = starts[k]
        tau = t - k * T_S
        return ([th0[i] + v0_[i] * tau + 0.5 * a[i] * tau * tau for i in range(5)],
                [v0_[i] + a[i] * tau for i in range(5)])
    return points, exact


@pytest.mark.parametrize("tick_us", [1000, 3000, 4000, 7300, 10000])
def test_interpolation_is_exact_on_a_constant_acceleration_plan(lib, tick_us):
    rng = random.Random(tick_us)
    tick_ns = tick_us * 1000
    d, a = fresh_session(lib, tick_ns=tick_ns, brake=50.0)
    v0 = _rand_vec(rng, 5, 1.0)
    accels = [[rng.uniform(-50, 50) for _ in range(5)] for _ in range(17)]
    points, exact = piecewise_plan(rng, THETA0, v0, accels)
    d.receive(a.command(0, points, brake=50.0), a.addr, T0 - 1)
    worst_th = worst_v = 0.0
    n_ticks = int(0.17e9 // tick_ns)
    sent_ticks = []
    for k in range(n_ticks):
        now = T0 + k * tick_ns
        r, ref = d.tick(now, THETA0 if k == 0 else exact(k * tick_ns * 1e-9)[0],
                        v0 if k == 0 else exact(k * tick_ns * 1e-9)[1])
        assert r == 0
        th, v = exact((k + 1) * tick_ns * 1e-9)
        worst_th = max(worst_th, max(abs(ref.theta_rad[i] - th[i]) for i in range(5)))
        worst_v = max(worst_v, max(abs(ref.theta_dot_rad_s[i] - v[i]) for i in range(5)))
        sent_ticks.append(now)
    assert worst_th < 1e-11 and worst_v < 1e-9
    assert d.counters()["interp_clamps"] == 0
    # one STATE per plan step, sampled at the first tick at or after its boundary, echoing the
    # plan point reached at that boundary
    got = states(a, d.take_sent())
    n_steps = (n_ticks - 1) * tick_ns // STEP_NS + 1
    assert [s.payload.tick for s in got] == list(range(n_steps))
    for s in got:
        n = s.payload.tick
        sample_ns = min(t for t in sent_ticks if t - T0 >= n * STEP_NS)
        assert s.payload.sample_lag_ns == sample_ns - T0 - n * STEP_NS
        assert s.header.stamp_ns == sample_ns
        if n >= 1:
            assert (s.payload.applied_step, s.payload.applied_point) == (0, n - 1)
    if STEP_NS % tick_ns == 0:
        assert {s.payload.sample_lag_ns for s in got} == {0}


def test_a_jump_beyond_the_braking_deceleration_is_clamped_and_counted(lib):
    d, a = fresh_session(lib, tick_ns=2_000_000)
    far = tuple(x + 1.0 for x in THETA0)
    d.receive(a.command(0, [(far, (0.0,) * 5)], brake=20.0), a.addr, T0 - 1)
    prev_v, worst = None, 0.0
    for k in range(30):
        _, ref = d.tick(T0 + k * 2_000_000, THETA0)
        if prev_v is not None:
            worst = max(worst, abs(ref.theta_dot_rad_s[0] - prev_v) / 2e-3)
        prev_v = ref.theta_dot_rad_s[0]
    assert worst == pytest.approx(20.0, rel=1e-9)  # the acceleration stays at the plan's brake_decel
    assert d.counters()["interp_clamps"] > 0
    last = states(a, d.take_sent())[-1]
    assert 0 < last.payload.interp_clamps <= d.counters()["interp_clamps"]


def test_missed_commands_follow_the_plan_then_the_braking_law(lib):
    d, a = fresh_session(lib)
    pts, _ = piecewise_plan(None, THETA0, (0.0,) * 5, [[60.0, -60.0, 30.0, 0.0, 80.0]] * 3)
    d.receive(a.command(0, pts, brake=80.0), a.addr, T0 - 1)
    targets = []
    for k in range(12):
        _, ref = d.tick(T0 + k * STEP_NS, THETA0)
        targets.append(ref)
    got = states(a, d.take_sent())
    echo = [(s.payload.applied_step, s.payload.applied_point) for s in got[1:]]
    assert echo == [(0, j) for j in range(11)]
    assert got[-1].payload.missed_commands == 10
    # past the plan's end the reference at each boundary is the braking law from the last point
    th, v = pts[-1]
    for k in range(3, 11):
        th, v = P.brake_step(th, v, 80.0, T_S)
        assert targets[k].theta_rad == pytest.approx(th, abs=1e-12)
        assert targets[k].theta_dot_rad_s == pytest.approx(v, abs=1e-9)
    c = d.counters()
    assert c["plan_points_followed"] == 2 and c["braking_ticks"] == 9


def test_a_newer_plan_is_entered_on_the_plan_clock(lib):
    d, a = fresh_session(lib)
    pts = [(THETA0, (0.0,) * 5)] * 10
    d.receive(a.command(0, pts), a.addr, T0 - 1)
    for k in range(4):
        d.tick(T0 + k * STEP_NS, THETA0)
    # a plan labelled step 1 arrives while the driver applies point 3 of step 0: entered at point 3
    d.receive(a.command(1, pts), a.addr, T0 + 3 * STEP_NS + 1)
    for k in range(4, 6):
        d.tick(T0 + k * STEP_NS, THETA0)
    got = states(a, d.take_sent())
    assert (got[-1].payload.applied_step, got[-1].payload.applied_point) == (1, 3)
    assert d.counters()["plans_entered_late"] == 1


def test_hold_zeroes_the_target_velocity_and_keeps_the_target(lib):
    d, a = fresh_session(lib)
    d.receive(a.command(0, [(THETA0, (0.0,) * 5)]), a.addr, T0 - 1)
    for k in range(3):
        d.tick(T0 + k * STEP_NS, THETA0)
    d.receive(a.command(1, hold_point(), hold=True), a.addr, T0 + 2 * STEP_NS + 1)
    for k in range(3, 8):
        _, ref = d.tick(T0 + k * STEP_NS, THETA0)
    assert ref.theta_rad == pytest.approx(THETA0, abs=1e-12) and ref.theta_dot_rad_s == pytest.approx((0.0,) * 5)
    got = states(a, d.take_sent())
    assert got[-1].payload.cmd_seq == a.seq  # the HOLD is echoed as the newest command applied
    # the echo stays at the point applied before the HOLD (point 2: braking past the 1-point plan)
    assert (got[-1].payload.applied_step, got[-1].payload.applied_point) == (0, 2)


def test_missed_ticks_are_skipped_and_the_plan_clock_follows(lib):
    tick = 4_000_000
    d, a = fresh_session(lib, tick_ns=tick)
    pts = [(THETA0, (0.0,) * 5)] * 17
    d.receive(a.command(0, pts), a.addr, T0 - 1)
    for k in range(5):
        d.tick(T0 + k * tick, THETA0)
    d.take_sent()
    # the caller ran late: the next tick comes 6 ticks after the last one (5 skipped)
    now = T0 + 10 * tick
    d.tick(now, THETA0)
    (s,) = states(a, d.take_sent())
    assert s.payload.missed_ticks == 5 and d.counters()["missed_ticks"] == 5
    assert s.payload.tick == 4 and s.payload.sample_lag_ns == 0  # 40 ms: boundaries 2 and 3 had no STATE
    assert (s.payload.applied_step, s.payload.applied_point) == (0, 3)


def test_no_plan_at_start_brakes_from_the_measured_state_then_holds(lib):
    d = Driver(lib, psk=PSK, tick_ns=2_000_000, brake=100.0)
    v0 = (2.0, -1.0, 0.0, 0.5, 0.0)
    prev, worst, ref = None, 0.0, None
    theta, vel = THETA0, v0
    for k in range(40):
        r, ref = d.tick(T0 + k * 2_000_000, theta, vel)
        assert r == 0
        if prev is not None:
            worst = max(worst, max(abs(ref.theta_dot_rad_s[i] - prev[i]) / 2e-3 for i in range(5)))
        prev = tuple(ref.theta_dot_rad_s)
        theta, vel = tuple(ref.theta_rad), tuple(ref.theta_dot_rad_s)  # a perfect servo
    assert tuple(ref.theta_dot_rad_s) == (0.0,) * 5
    assert worst <= 100.0 * (1 + 1e-9)
    th, v = THETA0, v0  # the braking law at 100 rad/s2 from the measured state, to rest
    for _ in range(10):
        th, v = P.brake_step(th, v, 100.0, T_S)
    assert v == (0.0,) * 5 and tuple(ref.theta_rad) == pytest.approx(th, abs=1e-12)


def test_init_refuses_a_tick_outside_1_to_10_ms_naming_it(lib):
    d = Driver(lib, psk=PSK, tick_ns=12_000_000)
    assert d.init_status == -1 and "tick_ns" in d.init_error and "12000000" in d.init_error
    d = Driver(lib, psk=b"short")
    assert d.init_status == -1 and "psk_len" in d.init_error


def test_a_non_finite_measurement_sends_no_state_and_moves_on(lib):
    d, a = fresh_session(lib)
    r, _ = d.tick(T0, THETA0)
    assert r == 0
    r, ref = d.tick(T0 + STEP_NS, (math.nan,) + THETA0[1:])
    assert r == -3 and all(math.isfinite(x) for x in ref.theta_rad)
    assert [s.payload.tick for s in states(a, d.take_sent())] == [0]
    assert d.counters()["bad_measurements"] == 1


def _accel_bound(refs, tick_s):
    return max(abs(b.theta_dot_rad_s[i] - a.theta_dot_rad_s[i]) / tick_s for a, b in zip(refs, refs[1:])
               for i in range(5))


@pytest.mark.parametrize("tick_us", [2000, 4000, 10000])
def test_a_plan_that_does_not_continue_the_reference_is_joined_within_bounds(lib, tick_us):
    """From rest onto a plan moving at 1 rad/s: the acceleration limit holds, and the reference
    joins the plan (position and velocity) instead of carrying a velocity error that flips sign at
    every boundary."""
    tick_ns = tick_us * 1000
    d, a = fresh_session(lib, tick_ns=tick_ns)
    pts = [(tuple(x + 1.0 * T_S * (j + 1) for x in THETA0), (1.0,) * 5) for j in range(17)]
    d.receive(a.command(0, pts, brake=100.0), a.addr, T0 - 1)
    refs, at_boundary = [], {}
    for k in range(int(0.17e9 // tick_ns)):
        _, ref = d.tick(T0 + k * tick_ns, THETA0)
        refs.append(ref)
        end = (k + 1) * tick_ns
        if end % STEP_NS == 0:
            at_boundary[end // STEP_NS] = ref
    assert _accel_bound(refs, tick_ns * 1e-9) <= 100.0 * (1 + 1e-9)
    checked = [n for n in sorted(at_boundary) if 6 <= n <= 17]  # joined after a few plan steps
    assert len(checked) >= 5
    for n in checked:  # exactly on the plan from then on
        assert tuple(at_boundary[n].theta_rad) == pytest.approx(pts[n - 1][0], abs=1e-12)
        assert tuple(at_boundary[n].theta_dot_rad_s) == pytest.approx(pts[n - 1][1], abs=1e-9)


def test_hold_while_moving_comes_to_rest_within_the_acceleration_limit(lib):
    d, a = fresh_session(lib, tick_ns=2_000_000)
    d.tick(T0, THETA0, (1.0,) * 5)
    d.receive(a.command(1, hold_point(), hold=True), a.addr, T0 + 1)
    refs = [d.tick(T0 + k * 2_000_000, THETA0)[1] for k in range(1, 60)]
    assert _accel_bound(refs, 2e-3) <= 100.0 * (1 + 1e-9)
    assert all(tuple(r.theta_dot_rad_s) == (0.0,) * 5 for r in refs[-10:])
    assert len({tuple(r.theta_rad) for r in refs[-10:]}) == 1


# --- hil_robot_sim end to end -----------------------------------------------------------------------

class Sim:
    """hil_robot_sim as a child process, started on a port and stopped by SIGTERM (or killed)."""

    def __init__(self, path, *args: str) -> None:
        self.proc = subprocess.Popen([str(path), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line.startswith("listening on "):
            self.proc.kill()
            raise AssertionError(f"hil_robot_sim did not start: {line!r} {self.proc.stderr.read()}")
        self.port = int(line.rsplit(":", 1)[1])

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=10)
        finally:
            self.proc.stdout.close()
            self.proc.stderr.close()


@pytest.fixture()
def key_file(tmp_path):
    return keys.write_key_file(tmp_path / "hil.key")


def trajectory(n_steps, amplitude=0.2, hz=1.0):
    """traj[i]: (theta, theta_dot) at i * 10 ms of a motion from THETA0 at rest, built from steps
    of constant acceleration (a controller's kind of plan): theta0 + A (1 - cos(w t)) on every motor."""
    w = 2 * math.pi * hz
    th, v = list(THETA0), [0.0] * 5
    out = [(tuple(th), tuple(v))]
    for i in range(n_steps):
        a = amplitude * w * w * math.cos(w * (i + 0.5) * T_S)
        th = [x + u * T_S + 0.5 * a * T_S * T_S for x, u in zip(th, v)]
        v = [u + a * T_S for u in v]
        out.append((tuple(th), tuple(v)))
    return out


def plan_at(traj, k):
    """The plan for step k: the states at the end of steps k .. k+16."""
    return [traj[min(k + j + 1, len(traj) - 1)] for j in range(17)]


def pace(t0, k):
    delay = t0 + k * T_S - time.monotonic()
    if delay > 0:
        time.sleep(delay)


def tracking_errors(samples, traj, shift=0):
    """Per fresh sample that echoes a plan point: |corrected theta - the trajectory at that point| (max over motors)."""
    out = []
    for s in samples:
        st = s.state
        if s.status != LinkStatus.FRESH or st.applied_step < 0:
            continue
        i = st.applied_step + st.applied_point + 1 + shift
        if 0 <= i < len(traj):
            out.append(max(abs(a - b) for a, b in zip(st.theta_rad, traj[i][0])))
    return out


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


@pytest.mark.parametrize("tick_ms", [1, 4, 10])
def test_hil_link_streams_to_hil_robot_sim_follows_brakes_and_resumes_after_a_restart(built, key_file, tick_ms,
                                                                                       tmp_path):
    sim_path = built[1]
    sim = Sim(sim_path, "--port", "0", "--tick-ms", str(tick_ms), "--key-file", str(key_file), "--lag-ms", "0.5")
    link = HilLink(LinkConfig(port=sim.port, psk=keys.load_key(key_file), protocol=0, reply_timeout_s=0.004))
    hello = P.Hello(step_s=T_S, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0, backlash_scale=1.0,
                    stiffness_scale=1.0, theta0_rad=THETA0, nonce=bytes(16))
    restarted = None
    try:
        first = link.open(hello)
        assert first.tick == 0 and first.applied_step == -1
        assert first.theta_rad == pytest.approx(THETA0, abs=1e-12)  # the plant started at theta0
        c = link.link_counters()
        assert (c["protocol"], c["tick_ms"]) == (3, tick_ms)
        traj = trajectory(400)
        t0 = time.monotonic()
        samples = []
        k = 0
        while k < 100:  # 1 s streamed, steps labelled by the wall clock (a late step is skipped)
            pace(t0, k)
            k = max(k, int((time.monotonic() - t0) / T_S))
            samples.append(link.exchange(k, k * T_S, plan_at(traj, k), brake_decel=50.0))
            last_label = k
            k += 1
        fresh = [s for s in samples if s.status == LinkStatus.FRESH]
        assert len(fresh) >= 50
        # the echo names the plan point the measurement belongs to: one step off fits much worse
        errors = tracking_errors(samples[20:], traj)
        assert len(errors) >= 30
        assert median(errors) < 0.3 * min(median(tracking_errors(samples[20:], traj, d)) for d in (-1, 1))
        # and the corrected measurement is on the plan point to within the plant's lag (0.5 ms at up to
        # 1.3 rad/s); one plan step off would be 8 mrad on average. Not every sample: where the loaded
        # machine made the driver skip ticks, the plant lagged for real.
        assert median(errors) < 1e-3 and sorted(errors)[3 * len(errors) // 4] < 2.5e-3
        # sampled at the first tick at or after each boundary: 0 when the tick divides 10 ms (4 ms:
        # 0 or 2 ms); later only when the driver skipped ticks in that plan step (the loaded machine)
        expected = {0, 2_000_000} if tick_ms == 4 else {0}
        pairs = [(a.state, b.state) for a, b in zip(fresh, fresh[1:]) if b.state.tick == a.state.tick + 1]
        assert len(pairs) >= 30
        for a, b in pairs:
            assert b.sample_lag_ns in expected or b.missed_ticks > a.missed_ticks, (a, b)
        assert all(s.state.sample_lag_ns < STEP_NS for s in fresh)

        # commands lost for 250 ms: the driver follows the plan (17 points), then brakes to rest
        time.sleep(0.25)
        k = last_label + 26
        t0 = time.monotonic() - k * T_S
        late = link.exchange(k, k * T_S, None, hold=True).state  # what the robot did meanwhile; it holds
        assert late.applied_step == last_label and late.applied_point >= 17
        assert max(abs(v) for v in late.theta_dot_rad_s) < 1e-6
        assert late.missed_commands >= 20
        # a still plan from where the robot is: followed again
        here = tuple(late.theta_rad)
        still = []
        for k in range(k + 1, k + 25):
            pace(t0, k)
            still.append(link.exchange(k, k * T_S, [(here, (0.0,) * 5)] * 17, brake_decel=50.0))
        assert sum(s.status == LinkStatus.FRESH for s in still) >= 10
        assert still[-1].state.applied_step >= k - 10  # (held when the newest exchange was stale)
        assert still[-1].state.theta_rad == pytest.approx(here, abs=1e-6)

        # the driver process is killed and restarted on the same port: the link resumes
        sim.stop(signal.SIGKILL)
        summary = tmp_path / "restarted.json"
        restarted = Sim(sim_path, "--port", str(sim.port), "--tick-ms", str(tick_ms), "--key-file", str(key_file),
                        "--lag-ms", "0.5", "--summary-json", str(summary))
        after = []
        for k in range(k + 1, k + 151):
            pace(t0, k)
            after.append(link.exchange(k, k * T_S, [(here, (0.0,) * 5)] * 17, brake_decel=50.0))
            assert after[-1].status != LinkStatus.TRIPPED, link.link_counters()
        c = link.link_counters()
        assert c["restarts"] == 1 and c["resumed"] == 1
        assert sum(s.status == LinkStatus.FRESH for s in after[-50:]) >= 25
        assert after[-1].state.applied_step >= k - 10
        # the new process started its plant at theta0 and joined the plan from there
        assert after[-1].state.theta_rad == pytest.approx(here, abs=1e-6)
        assert any(s.state.applied_step == -1 for s in after)
        link.close()
        assert restarted.stop() == 0
        restarted = None
        driver = json.loads(summary.read_text())
        # the old session's commands earned RESTART notices (at most one per 50 ms), then one session
        assert driver["restarts_sent"] >= 1 and driver["dropped"]["unknown_session"] >= driver["restarts_sent"]
        assert driver["sessions"] == 1 and driver["auth_dropped"] == driver["dropped"]["unknown_session"]
    finally:
        link.close()
        for p in (sim, restarted):
            if p is not None:
                p.stop()


def test_hil_robot_sim_exits_cleanly_on_sigterm_and_writes_its_counters(built, key_file, tmp_path):
    summary = tmp_path / "summary.json"
    sim = Sim(built[1], "--port", "0", "--key-file", str(key_file), "--summary-json", str(summary))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"MIHL\x02" + bytes(60), ("127.0.0.1", sim.port))  # a version-2 datagram: dropped, counted
        time.sleep(0.1)
    assert sim.stop() == 0
    counters = json.loads(summary.read_text())
    assert counters["dropped"] == {"bad_version": 1} and counters["protocol"] == 3 and counters["ticks"] > 0


def test_hil_robot_sim_runs_the_ticks_it_was_late_for_up_to_a_plan_step_and_skips_older_ones(built, key_file,
                                                                                            tmp_path):
    # the process is stopped for 60 ms at a 1 ms tick: on waking it runs the newest 10 deadlines (one
    # plan step's worth: its simulated servo ran on meanwhile) and skips the rest, counted as missed
    summary = tmp_path / "summary.json"
    sim = Sim(built[1], "--port", "0", "--tick-ms", "1", "--key-file", str(key_file), "--summary-json", str(summary))
    time.sleep(0.05)
    sim.proc.send_signal(signal.SIGSTOP)
    time.sleep(0.06)
    sim.proc.send_signal(signal.SIGCONT)
    time.sleep(0.05)
    assert sim.stop() == 0
    counters = json.loads(summary.read_text())
    assert counters["late_ticks"] >= 9  # 0 when every late deadline was skipped
    assert counters["missed_ticks"] >= 40  # 0 when every late deadline was run


def test_hil_robot_sim_refuses_a_key_file_others_can_read(built, key_file):
    key_file.chmod(0o644)
    done = subprocess.run([str(built[1]), "--port", "0", "--key-file", str(key_file)], capture_output=True, text=True,
                          timeout=10)
    assert done.returncode == 2
    assert "0644" in done.stderr and f"chmod 600 {key_file}" in done.stderr


def test_hil_robot_sim_without_a_key_listens_on_loopback_only(built):
    done = subprocess.run([str(built[1]), "--port", "0", "--host", "0.0.0.0"], capture_output=True, text=True,
                          timeout=10)
    assert done.returncode == 2 and "hil-key" in done.stderr


def test_reset_motion_mid_session_restarts_the_reference_and_the_tick_count_goes_on(lib):
    d, a = fresh_session(lib)
    for k in range(5):
        d.tick(T0 + k * STEP_NS, THETA0)
    m = Measurement()
    moved = tuple(x + 0.5 for x in THETA0)
    m.theta_rad[:] = list(moved)
    assert lib.hil_driver_reset_motion(d.mem, C.byref(m)) == 0
    for k in range(5, 8):
        _, ref = d.tick(T0 + k * STEP_NS, moved)
    assert tuple(ref.theta_rad) == pytest.approx(moved, abs=1e-12)
    assert [s.payload.tick for s in states(a, d.take_sent())] == list(range(8))


def test_states_say_holding_after_hold_after_without_a_command_and_fault_and_truth_when_set(lib):
    d, a = fresh_session(lib, hold_after_ns=30_000_000)
    d.tick(T0, THETA0)
    d.tick(T0 + STEP_NS, THETA0, fault=1)
    d.tick(T0 + 4 * STEP_NS, THETA0, truth_valid=1)
    got = states(a, d.take_sent())
    flags = [s.header.flags for s in got]
    assert not flags[0] & P.Flag.HOLDING and flags[1] & P.Flag.FAULT and not flags[0] & P.Flag.FAULT
    assert flags[2] & P.Flag.HOLDING and flags[2] & P.Flag.TRUTH_VALID


@pytest.mark.parametrize("tick_us", [1000, 4000, 7300, 10000])
def test_a_states_cmd_seq_is_the_command_whose_plan_point_it_echoes(lib, tick_us):
    """With a tick below the plan step the next segment is decided before the boundary's STATE is
    sampled: the STATE still names the command of the segment that ended, with its plan point."""
    tick_ns = tick_us * 1000
    d, a = fresh_session(lib, tick_ns=tick_ns)
    pts = [(THETA0, (0.0,) * 5)] * 17
    seq_of = {}
    rng = random.Random(tick_us)
    t = 0
    for k in range(30):  # a command per plan step, landing anywhere within it
        arrive = k * STEP_NS + rng.randrange(STEP_NS)
        while t <= arrive:
            d.tick(T0 + t, THETA0)
            t += tick_ns
        d.receive(a.command(k, pts, stamp_ns=1000 + k), a.addr, T0 + arrive)
        seq_of[k] = a.seq
    got = [s.payload for s in states(a, d.take_sent()) if s.payload.applied_step >= 0]
    assert len(got) >= 20
    for st in got:
        assert st.cmd_seq == seq_of[st.applied_step] and st.cmd_stamp_ns == 1000 + st.applied_step


def test_a_second_adapter_takes_the_robot_over_and_the_first_one_trips_without_fighting(built, key_file, tmp_path):
    summary = tmp_path / "driver.json"
    sim = Sim(built[1], "--port", "0", "--tick-ms", "4", "--key-file", str(key_file), "--summary-json", str(summary))
    psk = keys.load_key(key_file)
    hello = P.Hello(step_s=T_S, noise_seed=0, tau_noise_scale=1.0, friction_scale=1.0, backlash_scale=1.0,
                    stiffness_scale=1.0, theta0_rad=THETA0, nonce=bytes(16))
    # (a resume only after 0.15 s: the RESTART notice, not the race with it, is under test)
    first = HilLink(LinkConfig(port=sim.port, psk=psk, protocol=3, resume_after_s=0.15))
    second = HilLink(LinkConfig(port=sim.port, psk=psk, protocol=3))
    still = [(THETA0, (0.0,) * 5)] * 17
    try:
        first.open(hello)
        t0 = time.monotonic()
        for k in range(10):
            pace(t0, k)
            first.exchange(k, k * T_S, still)
        second.open(hello)
        statuses = []
        for k in range(10, 60):  # both go on sending; the robot follows the newer session
            pace(t0, k)
            a, b = first.exchange(k, k * T_S, still), second.exchange(k, k * T_S, still)
            statuses.append((a.status, b.status))
        assert statuses[-1][0] == LinkStatus.TRIPPED  # displaced: no resume, the watchdog decides
        assert sum(b == LinkStatus.FRESH for _, b in statuses) >= 15
        assert first.link_counters()["resumed"] == 0 and second.link_counters()["resumed"] == 0
    finally:
        first.close()
        second.close()
        assert sim.stop() == 0
    driver = json.loads(summary.read_text())
    assert driver["sessions"] == 2 and driver["restarts_sent"] >= 1


def _emulator_hold_reference(theta, vel, a_max, tick_s, n_ticks):
    """The emulator's robot (cosim.hil.robot_session) told to HOLD while moving, with no plan: its
    plan-step decision brakes the target to rest (decide_step) and its interpolator follows; the
    reference at the end of each tick."""
    state = PlanState(target_rad=tuple(theta), target_vel=tuple(vel), braking_free=True)
    state.pending, state.pending_hold = P.Command(cmd_step=1, t_s=0.01, brake_decel=a_max,
                                                  points=(P.Point(theta_rad=THETA0, theta_dot_rad_s=(0.0,) * 5),)), True
    counters = collections.Counter()
    out = []
    per_segment = round(T_S / tick_s)
    for k in range(n_ticks):
        if k % per_segment == 0:
            decide_step(state, counters, T_S, a_max)
            target = (state.target_rad, state.target_vel)
            accels = segment_accels(theta, vel, target[0], target[1], T_S, a_max)[:2]
        theta, vel = move_in_segment(theta, vel, accels, (k % per_segment) * tick_s, tick_s, T_S)
        if (k + 1) % per_segment == 0:
            theta, vel = snap_to_target(theta, vel, target[0], target[1])
        out.append((theta, vel))
    return out


@pytest.mark.parametrize("v0,tick_us", [(1.0, 2000), (18.0, 2000), (18.0, 5000), (-7.0, 1000)])
def test_hold_while_moving_gives_the_emulators_reference_and_comes_to_rest(lib, v0, tick_us):
    """A HOLD reaching a robot that moves at v0: the target brakes to rest (never a dead stop),
    the reference equals the emulator's tick by tick, stays within the driver's 100 rad/s2 and
    ends at rest where the braking took it."""
    tick_ns = tick_us * 1000
    d, a = fresh_session(lib, tick_ns=tick_ns)
    v = (v0, 0.5 * v0, 0.0, -0.2 * v0, 0.1)
    n = int(1.2e9 // tick_ns)
    expected = _emulator_hold_reference(THETA0, v, 100.0, tick_ns * 1e-9, n)
    d.receive(a.command(1, hold_point(), hold=True), a.addr, T0 - 1)
    refs = [d.tick(T0 + k * tick_ns, THETA0, v if k == 0 else (0.0,) * 5)[1] for k in range(n)]
    worst = max(abs(r.theta_rad[i] - e[0][i]) + abs(r.theta_dot_rad_s[i] - e[1][i]) * T_S
                for r, e in zip(refs, expected) for i in range(5))
    assert worst < 1e-9
    assert _accel_bound(refs, tick_ns * 1e-9) <= 100.0 * (1 + 1e-6)
    assert tuple(refs[-1].theta_dot_rad_s) == (0.0,) * 5 and tuple(refs[-1].theta_rad) == expected[-1][0]
    assert abs(refs[-1].theta_rad[0] - THETA0[0]) >= 0.5 * v0 * v0 / 100.0 - 1e-9  # it braked, forward
