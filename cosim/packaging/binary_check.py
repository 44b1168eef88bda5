"""What a built shared library needs and exports, read with binutils for any platform of the table.

The native FMU's build checks both after linking (:mod:`cosim.packaging.native_fmu`): a binary
that needs a library a plain host lacks, or exports more than the ``fmi2*`` functions (a name
clash in the importer's process), is a build error, not a report from a user.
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
        return re.findall(r"^\s*\[\s*\d+\]\s+(\S+)", table[1], flags=re.MULTILINE) if len(table) == 2 else []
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
