"""A failing FMI call in a fresh interpreter, then terminate, free and the process's exit.

pythonfmu 0.7.0's native library freed a failed slave's Python objects twice (see
plant_models/fmi_failure.py), which only shows when the instance is freed and the process ends:
so the run is a child process, judged by its exit code and what it printed.

How the child ends is the caller's choice. With our native library (what ``cosim build`` ships) it
exits normally, unload handlers and all, and that exit is judged. pythonfmu's own library also
has a use-after-free at process exit that does not depend on any failure (``docs/design.md``,
"corrupted double-linked list", seen once in 6 CI runs of the refused-step test, 0 of 370 runs
here): every process of ours that loads it leaves with ``os._exit`` after flushing (cosim.cli,
tests/conftest.py), so a child judging that library does the same (``exit="os._exit"``).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def fail_then_free(fmu: Path | str, model_identifier: str, failing: str,
                   exit: str = "normal") -> tuple[int, str]:
    """(exit code, output) of a child that instantiates ``fmu``, enters initialization mode, runs
    the statements ``failing`` (``s`` is the FMU2Slave, ``vr`` the value references; an exception
    is printed as "FAILED <text>"), then terminates and frees the instance ("FREED") and exits:
    ``exit="normal"`` returns from the interpreter, ``"os._exit"`` leaves as the project's
    processes do (the module docstring says when)."""
    if exit not in ("normal", "os._exit"):
        raise ValueError(f"exit: expected 'normal' or 'os._exit', got {exit!r}")
    fmu = str(fmu)
    body = textwrap.indent(textwrap.dedent(failing).strip(), "    ")
    script = textwrap.dedent(f"""
        import gc
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        md = read_model_description({fmu!r})
        vr = {{v.name: v.valueReference for v in md.modelVariables}}
        s = FMU2Slave(guid=md.guid, unzipDirectory=extract({fmu!r}), modelIdentifier={model_identifier!r},
                      instanceName="p")
        s.instantiate(loggingOn=True)
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        try:
        {{body}}
        except Exception as exc:
            print("FAILED", exc, flush=True)
        gc.collect()
        s.terminate()
        s.freeInstance()
        gc.collect()
        print("FREED", flush=True)
    """).replace("{body}", body)
    if exit == "os._exit":
        script += "import os, sys\nsys.stderr.flush()\nos._exit(0)\n"
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    return done.returncode, done.stdout + done.stderr
