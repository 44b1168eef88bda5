"""What a built shared library needs and exports, read with binutils for any platform of the table.

The native FMU's build checks both after linking (:mod:`cosim.packaging.native_fmu`): a binary
that needs a library a plain host lacks, or exports more than the ``fmi2*`` functions (a name
clash in the importer's process), is a build error, not a report from a user.
:func:`binary_platform` reads which platform a file of compiled code is for from its header (the
test that every FMU ships binaries only for platforms it runs on uses it).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from cosim.core.errors import BuildError
from cosim.packaging.platforms import Platform

#: The shared libraries a binary may need: what every host of its kind has (libc and libm; on
#: Windows the kernel and the C runtime every Windows has, msvcrt.dll).
ALLOWED_LIBRARIES = {False: ("libc.so", "libm.so", "ld-linux"), True: ("kernel32.dll", "msvcrt.dll")}


def _binutil(target: Platform, name: str) -> str:
    path = shutil.which(target.tool(name))
    if path is None:
        raise BuildError(f"{target.tool(name)} not found: the {target.name} binary cannot be checked")
    return path


def _objdump(library: Path, target: Platform) -> str:
    done = subprocess.run([_binutil(target, "objdump"), "-p", str(library)], capture_output=True, text=True)
    if done.returncode != 0:
        raise BuildError(f"objdump -p {library.name} failed: {(done.stdout + done.stderr).strip()[:2000]}")
    return done.stdout


def needed_libraries(library: Path, target: Platform) -> list[str]:
    """The shared libraries ``library`` names as its dependencies (ELF NEEDED, PE ``DLL Name``)."""
    pattern = r"^\s*DLL Name:\s*(\S+)" if target.windows else r"^\s*NEEDED\s+(\S+)"
    return re.findall(pattern, _objdump(library, target), flags=re.MULTILINE)


def exported_functions(library: Path, target: Platform) -> list[str]:
    """The names ``library`` exports (ELF: its defined dynamic symbols; PE: its export table)."""
    if target.windows:
        text = _objdump(library, target)
        table = text.split("[Ordinal/Name Pointer] Table", 1)
        if len(table) != 2:
            return []
        names = table[1].split("\n\n", 1)[0]  # the table ends at the first blank line
        return re.findall(r"^\s*\[\s*\d+\]\s+(\S+)", names, flags=re.MULTILINE)
    done = subprocess.run([_binutil(target, "nm"), "-D", "--defined-only", str(library)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        raise BuildError(f"nm -D {library.name} failed: {done.stderr.strip()[:2000]}")
    return [line.split()[-1] for line in done.stdout.splitlines() if line.strip()]


def check_binary(library: Path, target: Platform, *, label: str, export_prefix: str = "fmi2") -> list[str]:
    """The libraries ``library`` needs; BuildError if one is not allowed (:data:`ALLOWED_LIBRARIES`)
    or a name it exports does not start with ``export_prefix``."""
    names = needed_libraries(library, target)
    allowed = ALLOWED_LIBRARIES[target.windows]
    extra = [n for n in names if not any(n.lower().startswith(a) for a in allowed)]
    if extra:
        raise BuildError(f"{label}: the {target.name} binary needs {extra}; expected only {list(allowed)}")
    exported = exported_functions(library, target)
    foreign = [n for n in exported if not n.startswith(export_prefix)]
    if not exported or foreign:
        raise BuildError(f"{label}: the {target.name} binary exports {foreign or 'nothing'}; "
                         f"expected only {export_prefix}* functions")
    return names


#: ELF e_machine and PE machine codes of the architectures of the table (the FMI 3.0 names).
_ELF_MACHINES = {62: "x86_64", 183: "aarch64", 3: "x86"}
_PE_MACHINES = {0x8664: "x86_64", 0xAA64: "aarch64", 0x14C: "x86"}
_MACHO_MAGICS = (b"\xcf\xfa\xed\xfe", b"\xce\xfa\xed\xfe", b"\xca\xfe\xba\xbe")


def binary_platform(data: bytes) -> str | None:
    """The FMI 3.0 platform tuple compiled code in ``data`` runs on (``x86_64-linux``,
    ``x86_64-windows``, ``aarch64-linux``, ``*-darwin``), read from its header; None if ``data`` is
    not an ELF, PE or Mach-O file. ``?`` stands for an architecture this table does not know."""
    if data[:4] == b"\x7fELF" and len(data) >= 20:
        return f"{_ELF_MACHINES.get(int.from_bytes(data[18:20], 'little'), '?')}-linux"
    if data[:2] == b"MZ" and len(data) >= 0x40:
        pe = int.from_bytes(data[0x3C:0x40], "little")
        if data[pe:pe + 4] == b"PE\0\0":
            return f"{_PE_MACHINES.get(int.from_bytes(data[pe + 4:pe + 6], 'little'), '?')}-windows"
        return None
    if data[:4] in _MACHO_MAGICS:
        return "?-darwin"
    return None
