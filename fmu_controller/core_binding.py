"""The controller core's C library (``native/nm_core.h``) in Python, through cffi.

The binding is generated from that one header when the library is loaded: its declarations are
the header's lines without the preprocessor's (an integer ``#define`` stays, cffi reads it as a
constant) and without ``NM_CORE_API``. No C struct is mirrored here: an instance is an opaque
pointer, its values are the variable table's arrays (one per FMI type, indexed by slot), and the
library says itself which name, type and slot each value reference has, which
:func:`load_library` checks against :data:`fmu_controller.controller_spec.VARIABLES` (a library
built from another table is refused, naming the first difference).

Where the library is: ``compiled/core/`` inside this package, with the header it was built from
(the binding reads that copy: the C sources are not bundled). ``python -m cosim build`` puts it
there in TendonMpc.fmu's copy of the package (:mod:`cosim.packaging.core_library`).
"""

from __future__ import annotations

import functools
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

#: The header in the source tree; the build copies it next to the library it describes.
HEADER = Path(__file__).with_name("native") / "nm_core.h"
LIBRARY_NAME = "libtendon_mpc_core.so" if sys.platform != "win32" else "tendon_mpc_core.dll"
#: The folder of the library inside this package (the build writes it; git ignores it).
LIBRARY_DIR = Path(__file__).with_name("compiled") / "core"
#: nm_core_variable_type's numbers.
TYPES = ("Real", "Integer", "Boolean", "String")
_INTEGER_DEFINE = re.compile(r"#define\s+\w+\s+-?\d+\s*$")


class CoreLibraryError(RuntimeError):
    """The core library is missing, cannot be loaded, or was built from another variable table."""


def declarations(header: str) -> str:
    """What cffi declares from ``header``'s text (see the module docstring)."""
    kept = [line for line in header.splitlines()
            if not line.lstrip().startswith("#") or _INTEGER_DEFINE.match(line.strip())]
    return "\n".join(kept).replace("NM_CORE_API ", "")


def library_path() -> Path:
    """This package's core library for this machine (it may not exist: :func:`load_library` says so)."""
    return LIBRARY_DIR / LIBRARY_NAME


@dataclass(frozen=True)
class CoreLibrary:
    """A loaded core library: cffi's ``ffi`` and ``lib``, and each variable's (type, slot) by name."""

    ffi: object
    lib: object
    path: Path
    slots: dict[str, tuple[str, int]]
    counts: dict[str, int]


@functools.lru_cache(maxsize=4)
def load_library(path: Path | None = None, expected: tuple[tuple[str, str], ...] | None = None) -> CoreLibrary:
    """The core library at ``path`` (default :func:`library_path`), its table checked against
    ``expected`` ((name, FMI type) per value reference; default the controller's VARIABLES).

    Raises:
        CoreLibraryError: no such file, not loadable, or another table.
    """
    import cffi

    path = Path(path) if path is not None else library_path()
    if expected is None:
        from fmu_controller.controller_spec import VARIABLES

        expected = tuple((v.name, v.type) for v in VARIABLES)
    if not path.is_file():
        raise CoreLibraryError(f"controller core library: expected {path}, which does not exist "
                               f"(python -m cosim build makes it)")
    header = path.with_name(HEADER.name)
    ffi = cffi.FFI()
    ffi.cdef(declarations((header if header.is_file() else HEADER).read_text()))
    try:
        lib = ffi.dlopen(str(path))
    except OSError as exc:
        raise CoreLibraryError(f"controller core library {path}: cannot be loaded ({exc})") from exc
    # its own table, checked: a library built from another controller_spec would read and write
    # other variables' slots
    slots, counts = _checked_table(ffi, lib, path, expected)
    return CoreLibrary(ffi=ffi, lib=lib, path=path, slots=slots, counts=counts)


def _checked_table(ffi, lib, path: Path, expected: Sequence[tuple[str, str]]
                   ) -> tuple[dict[str, tuple[str, int]], dict[str, int]]:
    """(name -> (type, slot), type -> count) of the library's table, which must be ``expected``."""
    n = lib.nm_core_variable_count()
    if n != len(expected):
        raise CoreLibraryError(f"controller core library {path}: built for {n} variables, expected {len(expected)} "
                               f"(rebuild it: python -m cosim build)")
    slots: dict[str, tuple[str, int]] = {}
    counts = {t: 0 for t in TYPES}
    for vr, (name, typ) in enumerate(expected):
        got = (ffi.string(lib.nm_core_variable_name(vr)).decode(), TYPES[lib.nm_core_variable_type(vr)])
        if got != (name, typ):
            raise CoreLibraryError(f"controller core library {path}: value reference {vr} is {got}, expected "
                                   f"{(name, typ)} (rebuild it: python -m cosim build)")
        slots[name] = (typ, lib.nm_core_variable_slot(vr))
        counts[typ] += 1
    return slots, counts


class CoreInstance:
    """One controller instance of the core: its value arrays as numpy views of the C memory
    (``reals``, ``integers``, ``booleans``), strings by slot, the lifecycle calls and the messages
    each call queued. Freed with the object."""

    def __init__(self, library: CoreLibrary, resources: Path | str) -> None:
        ffi, lib = library.ffi, library.lib
        handle = lib.nm_core_new(str(resources).encode(), 1)
        if handle == ffi.NULL:
            raise MemoryError("controller core: out of memory for a new instance")
        self._library = library
        self._handle = ffi.gc(handle, lib.nm_core_free)
        counts = library.counts
        self.reals = np.frombuffer(ffi.buffer(lib.nm_core_reals(handle), 8 * counts["Real"]), dtype=np.float64)
        self.integers = np.frombuffer(ffi.buffer(lib.nm_core_integers(handle), ffi.sizeof("int") * counts["Integer"]),
                                      dtype=np.intc)
        self.booleans = np.frombuffer(ffi.buffer(lib.nm_core_booleans(handle), ffi.sizeof("int") * counts["Boolean"]),
                                      dtype=np.intc)

    @property
    def library(self) -> CoreLibrary:
        return self._library

    def has_horizon(self, n: int) -> bool:
        """Whether horizon ``n`` is compiled into the library."""
        return bool(self._library.lib.nm_core_has_horizon(n))

    def max_horizon(self) -> int:
        return int(self._library.lib.nm_core_max_horizon())

    def set_horizon(self, entry: object) -> None:
        """Run a horizon from another library (:func:`fmu_controller.core_horizons.horizon_entry`;
        that library must stay loaded while this instance lives: it does, for the process)."""
        if not self._library.lib.nm_core_set_horizon(self._handle, entry):
            raise ValueError("controller core: the horizon entry is NULL or out of range")

    def string(self, slot: int) -> str:
        text = self._library.lib.nm_core_string(self._handle, slot)
        return "" if text == self._library.ffi.NULL else self._library.ffi.string(text).decode(errors="replace")

    def set_string(self, slot: int, text: str) -> None:
        if not self._library.lib.nm_core_set_string(self._handle, slot, str(text).encode()):
            raise MemoryError(f"controller core: String slot {slot} cannot be set")

    def exit_initialization(self) -> tuple[int, list[tuple[int, str]]]:
        """(status, the messages it queued)."""
        return self._library.lib.nm_core_exit_initialization(self._handle), self._messages()

    def do_step(self, t: float, h: float) -> tuple[int, list[tuple[int, str]]]:
        """(status, the messages it queued)."""
        return self._library.lib.nm_core_do_step(self._handle, t, h), self._messages()

    def _messages(self) -> list[tuple[int, str]]:
        lib, ffi, h = self._library.lib, self._library.ffi, self._handle
        n = lib.nm_core_message_count(h)
        if n == 0:
            return []
        out = [(lib.nm_core_message_status(h, i), ffi.string(lib.nm_core_message_text(h, i)).decode(errors="replace"))
               for i in range(n)]
        dropped = lib.nm_core_messages_dropped(h)
        if dropped:
            out.append((1, f"controller core: {dropped} more messages of this call were dropped"))
        lib.nm_core_clear_messages(h)
        return out
