"""Builds the C robot-driver library (cosim/hil/driver_c) with the system compiler and binds it with
ctypes for the tests: the structs of hil_driver.h, checked against the compiler's sizes by a tiny
C harness built with it, and :class:`Driver`, one library instance on a clock the test passes in."""

from __future__ import annotations

import ctypes as C
import shutil
import subprocess
from pathlib import Path

import cosim

SOURCE_DIR = Path(cosim.__file__).resolve().parent / "hil" / "driver_c"
CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Werror"]

N_MOTORS, N_TORQUES, N_JOINTS, N_TIP, PLAN_POINTS = 5, 6, 8, 3, 17
DROP_COUNT = 15


def compiler() -> str | None:
    """The system C compiler, or None."""
    return shutil.which("cc") or shutil.which("gcc")


def build(out_dir: Path) -> tuple[Path, Path]:
    """Compile the library with the harness into a shared object, and hil_robot_sim; their paths."""
    cc = compiler()
    assert cc is not None
    harness = out_dir / "harness.c"
    harness.write_text(_HARNESS)
    lib = out_dir / "libhil_driver.so"
    sim = out_dir / "hil_robot_sim"
    for cmd in ([cc, *CFLAGS, "-fPIC", "-shared", f"-I{SOURCE_DIR}", str(SOURCE_DIR / "hil_driver.c"), str(harness),
                 "-o", str(lib), "-lm"],
                [cc, *CFLAGS, str(SOURCE_DIR / "hil_robot_sim.c"), str(SOURCE_DIR / "hil_driver.c"), "-o", str(sim),
                 "-lm"]):
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr}")
    return lib, sim


def build_fuzzer(out_dir: Path) -> tuple[Path, bool]:
    """The fuzzing program (below) linked with the library, with AddressSanitizer and
    UndefinedBehaviorSanitizer where the compiler has them; its path and whether it has them."""
    cc = compiler()
    assert cc is not None
    src = out_dir / "fuzz_driver.c"
    src.write_text(_FUZZER)
    exe = out_dir / "fuzz_driver"
    base = [cc, *CFLAGS, f"-I{SOURCE_DIR}", str(src), str(SOURCE_DIR / "hil_driver.c"), "-o", str(exe), "-lm"]
    sanitized = base + ["-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
    if subprocess.run(sanitized, capture_output=True).returncode == 0:
        return exe, True
    done = subprocess.run(base, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{' '.join(base)} failed:\n{done.stderr}")
    return exe, False


# Feeds a driver valid, bit-flipped, truncated and random datagrams of a live session (and resent
# HELLOs) while ticking it, with late ticks now and then; exits 1 if a tick fails or the servo
# reference leaves finite, bounded values. argv[1]: iterations, argv[2]: seed.
_FUZZER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "hil_driver.h"
static unsigned long long rs;
static unsigned long long xr(void) { rs ^= rs << 13; rs ^= rs >> 7; rs ^= rs << 17; return rs; }
static int rnd(void *u, uint8_t *b, size_t n) { (void)u; while (n--) *b++ = (uint8_t)xr(); return 0; }
int main(int argc, char **argv) {
    static hil_driver d;
    hil_driver_config cfg;
    char err[128];
    uint8_t psk[32], hk[32], sk[32], hello[512], out[2048];
    hil_message m, w;
    hil_addr a = {1, 2}, to;
    hil_measurement meas;
    hil_servo_ref ref;
    uint64_t now = 1000000000ull;
    long iters = argc > 1 ? atol(argv[1]) : 1000, it;
    int hn, n, i;
    rs = argc > 2 ? strtoull(argv[2], NULL, 10) * 2654435761ull + 88172645463325252ull : 88172645463325252ull;
    memset(psk, 7, sizeof psk);
    hil_driver_config_default(&cfg);
    cfg.psk = psk; cfg.psk_len = 32; cfg.random = rnd; cfg.tick_ns = 1000000u + (uint32_t)(xr() % 9000001u);
    if (hil_driver_init(&d, &cfg, err, sizeof err)) { puts(err); return 1; }
    hil_hello_key(psk, 32, hk);
    memset(&m, 0, sizeof m);
    m.header.version = 3; m.header.kind = HIL_KIND_HELLO; m.header.session = 77; m.header.seq = 1;
    m.u.hello.step_s = 0.01; memset(m.u.hello.nonce_a, 3, 16);
    hn = hil_encode(&m, hk, hello, sizeof hello);
    hil_driver_receive(&d, hello, (size_t)hn, &a, now);
    n = hil_driver_outbox_pop(&d, out, sizeof out, &to);
    if (n <= 0 || hil_decode(out, (size_t)n, 3, 1u << 5, hk, &w) != -1) { puts("no WELCOME"); return 1; }
    hil_session_key(psk, 32, 77, m.u.hello.nonce_a, w.u.welcome.nonce_r, sk);
    memset(&meas, 0, sizeof meas);
    memset(&ref, 0, sizeof ref);
    for (it = 0; it < iters; it++) {
        uint8_t buf[2048];
        size_t len;
        unsigned j;
        hil_message c;
        memset(&c, 0, sizeof c);
        c.header.version = 3; c.header.kind = (xr() % 9 == 0) ? HIL_KIND_BYE : HIL_KIND_COMMAND;
        c.header.session = (xr() % 13 == 0) ? (uint32_t)xr() : 77u; c.header.seq = (uint32_t)(it + 2);
        c.u.command.cmd_step = (uint32_t)(it / 3); c.u.command.n_points = 1 + (uint32_t)(xr() % 17);
        c.u.command.brake_decel = 1 + (double)(xr() % 200);
        for (j = 0; j < c.u.command.n_points; j++)
            for (i = 0; i < 5; i++) {
                c.u.command.points[j].theta_rad[i] = (double)(int)(xr() % 2000) / 100.0 - 10;
                c.u.command.points[j].theta_dot_rad_s[i] = (double)(int)(xr() % 2000) / 100.0 - 10;
            }
        if (xr() % 7 == 0) c.header.flags = HIL_FLAG_HOLD;
        len = (size_t)hil_encode(&c, sk, buf, sizeof buf);
        switch (xr() % 5) {
        case 1: buf[xr() % len] ^= (uint8_t)(1u << (xr() % 8)); break;
        case 2: len = xr() % 1500; for (j = 0; j < len; j++) buf[j] = (uint8_t)xr(); break;
        case 3: len = xr() % len; break;
        default: break;
        }
        hil_driver_receive(&d, buf, len, &a, now);
        if (xr() % 4 == 0) hil_driver_receive(&d, hello, (size_t)hn, &a, now);
        now += cfg.tick_ns * (1 + (xr() % 50 == 0 ? xr() % 20 : 0));
        for (i = 0; i < 5; i++) {
            meas.theta_rad[i] = ref.theta_rad[i];
            meas.theta_dot_rad_s[i] = ref.theta_dot_rad_s[i];
        }
        if (hil_driver_tick(&d, now, &meas, &ref) != HIL_OK) { puts("tick failed"); return 1; }
        for (i = 0; i < 5; i++)
            if (!(ref.theta_rad[i] > -1e6 && ref.theta_rad[i] < 1e6)) {
                printf("reference %g\n", ref.theta_rad[i]);
                return 1;
            }
        while (hil_driver_outbox_pop(&d, out, sizeof out, &to) > 0) {}
    }
    printf("ok: %u STATEs, %u auth drops\n", hil_driver_counters(&d)->states_sent,
           hil_driver_counters(&d)->auth_dropped);
    return 0;
}
"""


# The compiler's view of the structs, so that a mismatch with the ctypes mirror below fails loudly.
_HARNESS = r"""
#include <stddef.h>
#include "hil_driver.h"
size_t harness_sizeof(int which) {
    switch (which) {
    case 0: return sizeof(hil_header);
    case 1: return sizeof(hil_hello);
    case 2: return sizeof(hil_welcome);
    case 3: return sizeof(hil_command);
    case 4: return sizeof(hil_state);
    case 5: return sizeof(hil_restart);
    case 6: return sizeof(hil_message);
    case 7: return sizeof(hil_measurement);
    case 8: return sizeof(hil_servo_ref);
    case 9: return sizeof(hil_driver_config);
    case 10: return sizeof(hil_counters);
    case 11: return sizeof(hil_session_start);
    case 12: return offsetof(hil_state, missed_ticks);
    case 13: return offsetof(hil_counters, random_errors);
    case 14: return offsetof(hil_measurement, clamped);
    default: return 0;
    }
}
"""

D5 = C.c_double * N_MOTORS


class Header(C.Structure):
    _fields_ = [("version", C.c_uint8), ("kind", C.c_uint8), ("flags", C.c_uint16), ("session", C.c_uint32),
                ("seq", C.c_uint32), ("stamp_ns", C.c_uint64)]


class Point(C.Structure):
    _fields_ = [("theta_rad", D5), ("theta_dot_rad_s", D5)]


class Hello(C.Structure):
    _fields_ = [("step_s", C.c_double), ("noise_seed", C.c_int32), ("tau_noise_scale", C.c_double),
                ("friction_scale", C.c_double), ("backlash_scale", C.c_double), ("stiffness_scale", C.c_double),
                ("theta0_rad", D5), ("nonce_a", C.c_uint8 * 16)]


class Welcome(C.Structure):
    _fields_ = [("nonce_a", C.c_uint8 * 16), ("nonce_r", C.c_uint8 * 16), ("tick_ns", C.c_uint32),
                ("refuse_reason", C.c_uint32), ("boot_id", C.c_uint8 * 8)]


class Command(C.Structure):
    _fields_ = [("cmd_step", C.c_uint32), ("t_s", C.c_double), ("n_points", C.c_uint32), ("brake_decel", C.c_double),
                ("points", Point * PLAN_POINTS)]


class State(C.Structure):
    _fields_ = [("cmd_seq", C.c_uint32), ("cmd_stamp_ns", C.c_uint64), ("tick", C.c_uint32), ("t_s", C.c_double),
                ("theta_rad", D5), ("theta_dot_rad_s", D5), ("tau_mnm", C.c_double * N_TORQUES),
                ("q_rad", C.c_double * N_JOINTS), ("tip_m", C.c_double * N_TIP), ("rejected", C.c_uint32),
                ("clamped", C.c_uint32), ("applied_step", C.c_int32), ("applied_point", C.c_uint32),
                ("sample_lag_ns", C.c_uint32), ("missed_commands", C.c_uint32), ("interp_clamps", C.c_uint32),
                ("missed_ticks", C.c_uint32)]


class Restart(C.Structure):
    _fields_ = [("boot_id", C.c_uint8 * 8), ("seen_seq", C.c_uint32)]


class Payload(C.Union):
    _fields_ = [("hello", Hello), ("welcome", Welcome), ("command", Command), ("state", State), ("restart", Restart)]


class Message(C.Structure):
    _fields_ = [("header", Header), ("u", Payload)]


class Measurement(C.Structure):
    _fields_ = [("theta_rad", D5), ("theta_dot_rad_s", D5), ("tau_mnm", C.c_double * N_TORQUES),
                ("q_rad", C.c_double * N_JOINTS), ("tip_m", C.c_double * N_TIP), ("truth_valid", C.c_int),
                ("fault", C.c_int), ("rejected", C.c_uint32), ("clamped", C.c_uint32)]


class ServoRef(C.Structure):
    _fields_ = [("theta_rad", D5), ("theta_dot_rad_s", D5)]


class Addr(C.Structure):
    _fields_ = [("host", C.c_uint32), ("port", C.c_uint16)]


RANDOM_FN = C.CFUNCTYPE(C.c_int, C.c_void_p, C.POINTER(C.c_uint8), C.c_size_t)
SEND_FN = C.CFUNCTYPE(None, C.c_void_p, C.POINTER(C.c_uint8), C.c_size_t, C.POINTER(Addr))


class Config(C.Structure):
    _fields_ = [("psk", C.c_char_p), ("psk_len", C.c_size_t), ("tick_ns", C.c_uint32),
                ("brake_decel_rad_s2", C.c_double), ("hold_after_ns", C.c_uint64), ("random", RANDOM_FN),
                ("random_user", C.c_void_p), ("send", SEND_FN), ("send_user", C.c_void_p)]


COUNTER_NAMES = ["received", "ticks", "states_sent", "welcomes_sent", "restarts_sent", "restart_suppressed",
                 "hello_refused", "pending_sessions", "sessions", "commands_applied", "foreign_applied",
                 "missed_commands", "plan_points_followed", "braking_ticks", "plans_entered_late", "interp_clamps",
                 "missed_ticks", "bad_measurements", "outbox_overflow", "random_errors"]


class Counters(C.Structure):
    _fields_ = ([("dropped", C.c_uint32 * DROP_COUNT), ("auth_dropped", C.c_uint32)]
                + [(name, C.c_uint32) for name in COUNTER_NAMES])


class SessionStart(C.Structure):
    _fields_ = [("session", C.c_uint32), ("resume", C.c_int), ("hello", Hello)]


MIRRORS = [Header, Hello, Welcome, Command, State, Restart, Message, Measurement, ServoRef, Config, Counters,
           SessionStart]


def load(lib_path: Path) -> C.CDLL:
    """The library with its functions' signatures declared; checks the struct mirrors."""
    lib = C.CDLL(str(lib_path))
    P8, sz = C.POINTER(C.c_uint8), C.c_size_t
    sigs = {
        "harness_sizeof": (sz, [C.c_int]),
        "hil_sha256": (None, [C.c_char_p, sz, P8]),
        "hil_hmac_sha256": (None, [C.c_char_p, sz, C.c_char_p, sz, P8]),
        "hil_equal_ct": (C.c_int, [C.c_char_p, C.c_char_p, sz]),
        "hil_hello_key": (None, [C.c_char_p, sz, P8]),
        "hil_session_key": (None, [C.c_char_p, sz, C.c_uint32, C.c_char_p, C.c_char_p, P8]),
        "hil_encode": (C.c_int, [C.POINTER(Message), C.c_char_p, P8, sz]),
        "hil_peek_header": (C.c_int, [C.c_char_p, sz, C.c_uint, C.c_uint, C.POINTER(Header)]),
        "hil_decode": (C.c_int, [C.c_char_p, sz, C.c_uint, C.c_uint, C.c_char_p, C.POINTER(Message)]),
        "hil_brake_step": (None, [C.POINTER(C.c_double), C.POINTER(C.c_double), C.c_int, C.c_double, C.c_double]),
        "hil_drop_reason_name": (C.c_char_p, [C.c_int]),
        "hil_drop_reason_is_auth": (C.c_int, [C.c_int]),
        "hil_driver_size": (sz, []),
        "hil_driver_config_default": (None, [C.POINTER(Config)]),
        "hil_driver_init": (C.c_int, [C.c_void_p, C.POINTER(Config), C.c_char_p, sz]),
        "hil_driver_receive": (C.c_int, [C.c_void_p, C.c_char_p, sz, C.POINTER(Addr), C.c_uint64]),
        "hil_driver_tick": (C.c_int, [C.c_void_p, C.c_uint64, C.POINTER(Measurement), C.POINTER(ServoRef)]),
        "hil_driver_outbox_pop": (C.c_int, [C.c_void_p, P8, sz, C.POINTER(Addr)]),
        "hil_driver_take_session_start": (C.c_int, [C.c_void_p, C.POINTER(SessionStart)]),
        "hil_driver_reset_motion": (C.c_int, [C.c_void_p, C.POINTER(Measurement)]),
        "hil_driver_set_refusal": (C.c_int, [C.c_void_p, C.c_int]),
        "hil_driver_counters": (C.POINTER(Counters), [C.c_void_p]),
        "hil_driver_session": (C.c_uint32, [C.c_void_p]),
        "hil_driver_boot_id": (P8, [C.c_void_p]),
    }
    for name, (res, args) in sigs.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    for i, mirror in enumerate(MIRRORS):
        if lib.harness_sizeof(i) != C.sizeof(mirror):
            raise AssertionError(f"ctypes mirror {mirror.__name__}: {C.sizeof(mirror)} bytes, the compiler says "
                                 f"{lib.harness_sizeof(i)}")
    for i, (mirror, field) in enumerate([(State, "missed_ticks"), (Counters, "random_errors"),
                                         (Measurement, "clamped")], start=12):
        if lib.harness_sizeof(i) != getattr(mirror, field).offset:
            raise AssertionError(f"ctypes mirror {mirror.__name__}.{field}: offset differs from the compiler's")
    return lib


def drop_names(lib: C.CDLL) -> list[str]:
    return [lib.hil_drop_reason_name(i).decode() for i in range(DROP_COUNT)]


class Driver:
    """One hil_driver instance; ``receive``/``tick`` pass the test's clock; ``sent`` collects
    every datagram popped from the outbox as (bytes, (host, port))."""

    def __init__(self, lib: C.CDLL, *, tick_ns: int = 10_000_000, psk: bytes = b"", brake: float = 100.0,
                 random_bytes=None, hold_after_ns: int = 100_000_000) -> None:
        import os
        self.lib = lib
        self.mem = C.create_string_buffer(lib.hil_driver_size())
        cfg = Config()
        lib.hil_driver_config_default(C.byref(cfg))
        self._psk = C.create_string_buffer(psk, len(psk)) if psk else None
        cfg.psk = C.cast(self._psk, C.c_char_p) if psk else None
        cfg.psk_len = len(psk)
        cfg.tick_ns = tick_ns
        cfg.brake_decel_rad_s2 = brake
        cfg.hold_after_ns = hold_after_ns
        source = random_bytes or os.urandom

        def _random(user, buf, n):
            data = source(n)
            C.memmove(buf, data, n)
            return 0

        self._random = RANDOM_FN(_random)  # kept: the library calls it later
        cfg.random = self._random
        err = C.create_string_buffer(256)
        self.init_status = lib.hil_driver_init(self.mem, C.byref(cfg), err, 256)
        self.init_error = err.value.decode()
        self.sent: list[tuple[bytes, tuple[int, int]]] = []
        self.refs: list[ServoRef] = []

    def receive(self, data: bytes, addr: tuple[int, int], now_ns: int) -> int:
        r = self.lib.hil_driver_receive(self.mem, data, len(data), C.byref(Addr(*addr)), now_ns)
        self._pop()
        return r

    def tick(self, now_ns: int, theta=(0.0,) * 5, theta_dot=(0.0,) * 5, **extra) -> tuple[int, ServoRef]:
        m = Measurement()
        m.theta_rad[:] = list(theta)
        m.theta_dot_rad_s[:] = list(theta_dot)
        for k, v in extra.items():
            setattr(m, k, v)
        ref = ServoRef()
        r = self.lib.hil_driver_tick(self.mem, now_ns, C.byref(m), C.byref(ref))
        self._pop()
        return r, ref

    def _pop(self) -> None:
        buf = (C.c_uint8 * 2048)()
        addr = Addr()
        while True:
            n = self.lib.hil_driver_outbox_pop(self.mem, buf, 2048, C.byref(addr))
            if n <= 0:
                return
            self.sent.append((bytes(buf[:n]), (addr.host, addr.port)))

    def take_sent(self) -> list[tuple[bytes, tuple[int, int]]]:
        out, self.sent = self.sent, []
        return out

    def counters(self) -> dict:
        c = self.lib.hil_driver_counters(self.mem).contents
        names = drop_names(self.lib)
        out = {name: getattr(c, name) for name in COUNTER_NAMES}
        out["auth_dropped"] = c.auth_dropped
        out["dropped"] = {names[i]: c.dropped[i] for i in range(DROP_COUNT) if c.dropped[i]}
        return out

    def boot_id(self) -> bytes:
        return bytes(self.lib.hil_driver_boot_id(self.mem)[:8])

    def session(self) -> int:
        return self.lib.hil_driver_session(self.mem)

    def session_start(self) -> SessionStart | None:
        s = SessionStart()
        return s if self.lib.hil_driver_take_session_start(self.mem, C.byref(s)) else None
