"""The HIL soak's child processes: the key, the emulator (its port read from its output, stopped
with SIGTERM) and the master's runs (killed at a timeout).

Every child runs in its own session, so a terminal's Ctrl-C reaches the soak only and the soak
kills each child's whole process group itself. :mod:`cosim.tools.hil_soak` says what they run.
"""

from __future__ import annotations

import os
import re
import secrets
import signal
import subprocess
import threading
from pathlib import Path
from typing import Sequence

#: The line the emulator prints on stdout once it is bound: ``emulator listening on HOST:PORT``.
LISTENING = re.compile(r"listening on (\S+):(\d+)")


def make_key(path: Path, key_cmd: Sequence[str]) -> Path:
    """A key file at ``path`` (kept if it exists): by ``key_cmd PATH``, else 64 hex digits written here."""
    path = Path(path)
    if path.is_file():
        return path
    done = subprocess.run([*key_cmd, str(path)], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60)
    if done.returncode != 0 or not path.is_file():  # the command is missing (older tree): same format
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
    os.chmod(path, 0o600)
    return path


class EmulatorProcess:
    """The emulator child: started, its port read from stdout, stopped with SIGTERM."""

    def __init__(self, argv: Sequence[str], log_path: Path) -> None:
        self.log = log_path.open("w")
        self.proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=self.log, text=True, start_new_session=True)
        self._port: int | None = None
        self._seen = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:  # keeps draining so the pipe never fills
            self.log.write(line)
            self.log.flush()
            m = LISTENING.search(line)
            if m is not None and self._port is None:
                self._port = int(m.group(2))
                self._seen.set()
        self._seen.set()

    def port(self, timeout_s: float) -> int:
        """The port the emulator bound (RuntimeError when it exits or stays silent for ``timeout_s``)."""
        self._seen.wait(timeout_s)
        if self._port is None:
            code = self.proc.poll()
            state = (f"exited with code {code} before printing 'listening on HOST:PORT'" if code is not None
                     else f"printed no 'listening on HOST:PORT' line within {timeout_s:g} s")
            raise RuntimeError(f"the emulator {state} (see {self.log.name})")
        return self._port

    def stop(self) -> int | None:
        """SIGTERM (SIGKILL after 15 s), then its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # it writes its summary JSON at exit
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)
        self.log.close()
        return self.proc.returncode


def run_master(argv: Sequence[str], log_path: Path, timeout_s: float) -> tuple[int | None, str | None]:
    """(exit code, orchestration error or None). Exit 0 completed, 1 failed, 3 supervised stop:
    those are the run's own outcomes (run.json says which); anything else is an error."""
    with log_path.open("w") as log:
        proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            code = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return None, f"the run was killed after the {timeout_s:g} s timeout"
        except BaseException:  # Ctrl-C: its own session does not get the terminal's SIGINT
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise
    if code in (0, 1, 3):
        return code, None
    tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
    return code, f"the master exited with code {code}: {' / '.join(tail) or '(no output)'}"
