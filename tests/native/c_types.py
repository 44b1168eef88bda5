"""The core's C structures for ctypes, generated from its headers: no layout is written by hand.

The headers the tests call into (``nm_types.h`` and the module headers :data:`HEADERS` names) are
run through the C preprocessor with the generated headers they include and stand-ins for the
system ones (every macro expanded, so array lengths are numbers), and cffi parses the result.
:func:`ctypes_struct` then builds a ``ctypes.Structure`` of a typedef'd struct from cffi's
description of it, field by field, and checks that ctypes lays it out where the compiler does
(every field's offset and the size). A field added to a header is in the tests' structure at once.

Used by the native module tests, which call the core's C functions with ctypes (their libraries
are built from single modules with stand-ins, so no core API fits them).
"""

from __future__ import annotations

import ctypes
import functools
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

NATIVE_DIR = Path(__file__).resolve().parents[2] / "fmu_controller" / "native"

#: The headers whose structures tests use (nm_types.h first: the others include it).
HEADERS = ("nm_types.h", "nm_daqp_arena.h", "nm_path_build.h")
#: System headers they include: empty stand-ins (cffi knows size_t and the fixed-size integers).
_SYSTEM = ("stddef.h", "stdint.h", "stdarg.h", "stdio.h", "stdlib.h", "string.h", "math.h")
_PRIMITIVES = {"double": ctypes.c_double, "int": ctypes.c_int, "long": ctypes.c_long, "unsigned int": ctypes.c_uint,
               "size_t": ctypes.c_size_t, "char": ctypes.c_char, "unsigned char": ctypes.c_ubyte,
               "long long": ctypes.c_longlong, "float": ctypes.c_float}


def _preprocessor() -> str:
    """The C compiler (its preprocessor); without one the module that asked is skipped."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler: the native controller's headers cannot be read here", allow_module_level=True)
    return cc


@functools.lru_cache(maxsize=1)
def header_ffi():
    """cffi's FFI with every declaration of :data:`HEADERS`, as the compiler sees them."""
    import cffi

    from fmu_controller.native_constants import write_type_headers

    with tempfile.TemporaryDirectory(prefix="nm_headers_") as tmp:
        system = Path(tmp) / "system"
        system.mkdir()
        for name in _SYSTEM:
            (system / name).write_text("")
        write_type_headers(Path(tmp))
        source = Path(tmp) / "all.h"
        source.write_text("".join(f'#include "{h}"\n' for h in HEADERS))
        done = subprocess.run([_preprocessor(), "-E", "-P", "-nostdinc", "-DNM_NO_AVX2", "-D__attribute__(x)=", f"-I{system}", f"-I{tmp}",
                               f"-I{NATIVE_DIR}", str(source)], capture_output=True, text=True, timeout=60)
        if done.returncode != 0:
            raise RuntimeError(f"preprocessing {HEADERS} failed:\n{done.stderr[:2000]}")
    ffi = cffi.FFI()
    ffi.cdef(done.stdout)
    return ffi


def _ctype(t):
    """The ctypes type of cffi type ``t``."""
    if t.kind == "primitive":
        return _PRIMITIVES[t.cname]
    if t.kind == "array":
        return _ctype(t.item) * t.length
    if t.kind == "pointer":
        item = t.item
        if item.kind == "primitive" and item.cname == "char":
            return ctypes.c_char_p
        if item.kind in ("primitive", "struct"):
            return ctypes.POINTER(_ctype(item))
        return ctypes.c_void_p  # void *
    if t.kind == "struct":
        return _struct_of(t.cname)
    if t.kind == "function":  # a function pointer (cffi's type of one): called through, so with its signature
        result = None if t.result.kind == "void" else _ctype(t.result)
        return ctypes.CFUNCTYPE(result, *(_ctype(arg) for arg in t.args))
    raise TypeError(f"no ctypes type for {t.cname} ({t.kind})")


@functools.lru_cache(maxsize=None)
def _struct_of(cname: str) -> type[ctypes.Structure]:
    ffi = header_ffi()
    t = ffi.typeof(cname)
    if t.fields is None:  # an opaque struct: only pointed to
        return type(cname.replace(" ", "_"), (ctypes.Structure,), {})
    fields = [(name, _ctype(field.type)) for name, field in t.fields]
    struct = type(cname.replace(" ", "_"), (ctypes.Structure,), {"_fields_": fields})
    for name, field in t.fields:
        got = getattr(struct, name).offset
        if got != field.offset:
            raise AssertionError(f"{cname}.{name}: ctypes puts it at {got}, the compiler at {field.offset}")
    if ctypes.sizeof(struct) != ffi.sizeof(t):
        raise AssertionError(f"{cname}: ctypes size {ctypes.sizeof(struct)}, the compiler's {ffi.sizeof(t)}")
    return struct


def ctypes_struct(typedef: str) -> type[ctypes.Structure]:
    """The ctypes structure of the header's ``typedef`` name (e.g. ``"nm_config"``)."""
    return _struct_of(header_ffi().typeof(typedef).cname)
