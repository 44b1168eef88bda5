"""nm_text.c, the native code's one float formatter and message buffer, against Python.

``nm_float_repr`` must print ``repr(x)`` for every double: checked on every power of two of
either sign (2^-1074 .. 2^1023, where the rounding interval is lopsided: the first precision at
which printf's digits read back is one digit too long for 46 of them), the neighbours of every
power of ten, the switch between fixed and exponent notation, and a million random bit patterns
(a fixed seed). Cost: the million doubles take about 3 us each in C (2.7-3.1 s measured for
all of them in a C loop on the shared 2-core machine under load 5-9) plus about 3 s of Python
(repr and the comparison); the whole file took 13.6 s under load 4.8.
"""

from __future__ import annotations

import ctypes
import math
import time
from pathlib import Path

import numpy as np
import pytest

from tests.native.native_lib import build_library, ptr

HERE = Path(__file__).parent
RANDOM_VALUES = 1_000_000


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    lib = build_library(tmp_path_factory.mktemp("float_text"), ["nm_text.c", HERE / "float_text_batch.c"],
                        name="float_text")
    lib.float_text_batch.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_size_t, ctypes.c_char_p]
    lib.float_text_batch.restype = ctypes.c_size_t
    lib.text_str.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_size_t]
    lib.text_str.restype = ctypes.c_size_t
    lib.text_cut.argtypes = [ctypes.c_double, ctypes.c_char_p, ctypes.c_size_t]
    lib.text_cut.restype = ctypes.c_size_t
    return lib


def c_reprs(lib, values) -> list[str]:
    x = np.ascontiguousarray(values, dtype=np.float64)
    out = ctypes.create_string_buffer(32 * len(x) + 1)
    n = lib.float_text_batch(ptr(x), len(x), out)
    return out.raw[:n].decode().split("\n")[:-1]


def mismatches(lib, values) -> list[tuple[str, str]]:
    """(Python's repr, C's) of every value the two print differently."""
    values = np.asarray(values, dtype=np.float64)
    ours = c_reprs(lib, values)
    assert len(ours) == len(values)
    return [(repr(x), c) for x, c in zip(values.tolist(), ours) if repr(x) != c]


def test_every_power_of_two_of_either_sign_prints_as_python(lib):
    powers = [math.ldexp(1.0, k) for k in range(-1074, 1024)]
    assert powers[0] == 5e-324 and powers[-1] == 2.0 ** 1023
    assert mismatches(lib, powers + [-p for p in powers]) == []
    assert c_reprs(lib, [2.0 ** -44]) == ["5.684341886080802e-14"]  # 17 digits by the first precision that reads back


def test_a_million_random_doubles_print_as_python(lib):
    bits = np.random.default_rng(20251225).integers(0, 2 ** 64, RANDOM_VALUES, dtype=np.uint64, endpoint=False)
    values = bits.view(np.float64)
    values = values[np.isfinite(values)]
    assert len(values) > 0.99 * RANDOM_VALUES
    start = time.perf_counter()
    ours = c_reprs(lib, values)
    c_seconds = time.perf_counter() - start
    wrong = [(repr(x), c) for x, c in zip(values.tolist(), ours) if repr(x) != c]
    assert wrong == [], f"{len(wrong)} of {len(values)} differ, e.g. {wrong[:5]}"
    print(f"nm_float_repr: {len(values)} random doubles in {c_seconds:.2f} s")


def test_the_neighbours_of_every_power_of_ten_print_as_python(lib):
    # Where the decimal exponent changes: the digits of the nearest decimal and its neighbours
    # belong to different decades.
    values = []
    for k in range(-323, 309):
        p = float(f"1e{k}")
        below, above = p, p
        for _ in range(3):
            below, above = math.nextafter(below, 0.0), math.nextafter(above, math.inf)
            values += [below, above]
        values.append(p)
    values = [v for v in values if math.isfinite(v)]
    assert mismatches(lib, values + [-v for v in values]) == []


@pytest.mark.parametrize("x, text", [(0.0, "0.0"), (-0.0, "-0.0"), (math.inf, "inf"), (-math.inf, "-inf"),
                                     (math.nan, "nan"), (1e16, "1e+16"), (9999999999999998.0, "9999999999999998.0"),
                                     (1e-4, "0.0001"), (9.999999999999999e-05, "9.999999999999999e-05"),
                                     (1e-5, "1e-05"), (0.01, "0.01"), (123.0, "123.0"), (1e22, "1e+22"),
                                     (5e-324, "5e-324"), (1.7976931348623157e308, "1.7976931348623157e+308"),
                                     (-2.2250738585072014e-308, "-2.2250738585072014e-308"), (1e-11, "1e-11")])
def test_special_values_and_the_switch_to_exponent_notation(lib, x, text):
    assert repr(x) == text  # the table is Python's
    assert c_reprs(lib, [x]) == [text]


@pytest.mark.parametrize("s", ["plain", "it's", "say \"hi\"", "both ' and \"", "back\\slash",
                               "tab\tnew\nline\r", "\x01\x7f", "é ü 中", "nbsp\u00a0soft\u00adhyphen",
                               "line\u2028sep", "zero\ufeffwidth"])
def test_str_repr_is_pythons(lib, s):
    out = ctypes.create_string_buffer(256)
    lib.text_str(s.encode(), out, 256)
    assert out.value.decode() == repr(s)


def test_bytes_that_are_not_utf8_are_kept_and_nothing_is_read_past_the_end(lib):
    out = ctypes.create_string_buffer(64)
    # a lead byte of four with the terminator after it, a lone continuation byte
    for raw in (b"a\xf0", b"\xe2\x82", b"\x80b"):
        n = lib.text_str(raw, out, 64)
        assert out.raw[:n] == b"'" + raw + b"'"


def test_a_message_is_cut_at_its_buffer_and_always_terminated(lib):
    out = ctypes.create_string_buffer(64)
    n = lib.text_cut(0.1, out, 64)
    assert out.value == b"x = 0.1 s" and n == 9
    for cap in range(1, 12):
        buf = ctypes.create_string_buffer(b"#" * 16, 16)
        n = lib.text_cut(2.0 ** -44, buf, cap)
        assert n == cap - 1 and buf.raw[n] == 0 and buf.raw[cap:16] == b"#" * (16 - cap)
        assert buf.raw[:n] == b"x = 5.684341886080802e-14 s"[:n]
