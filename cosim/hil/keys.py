"""Pre-shared key files, the session-key derivation and the datagram tag (HMAC-SHA256).

A key file is a text file holding at least 32 hex digits (16 bytes; ``python -m cosim hil-key F``
writes 64, a 32-byte key); whitespace and line breaks between digits are ignored, lines starting
with ``#`` are comments. It must not be readable or writable by group or others (mode 0600 or
stricter): a key anyone on the machine can read authenticates nobody.

Keys (``docs/hil-protocol.md``, "Authentication", has a test vector checked by the tests), with
labels per protocol version (``v2`` or ``v3``: a key of one version never authenticates the other's
datagrams):

- hello key ``K_h = HMAC-SHA256(psk, b"MIHL v2 hello")``: tags HELLO and WELCOME, the two
  datagrams sent before both nonces are known (and, in v3, RESTART);
- session key ``K_s = HMAC-SHA256(psk, b"MIHL v2 session" | session (u32 LE) | nonce_a | nonce_r)``:
  tags every other datagram of that session. The robot's fresh nonce makes a recorded session
  useless in a new one; the adapter's makes a recorded WELCOME useless.
- tag = the first 16 bytes of ``HMAC-SHA256(key, every byte before the tag)``.

Without a key file both sides use the empty psk: the tags then only catch corruption (like the
CRC of version 1), which is why that is allowed on loopback only (see :func:`require_key_or_loopback`).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os
import shutil
import stat
import struct
import subprocess
from pathlib import Path

from cosim.hil.errors import HilConfigError, KeyFileError

#: Bytes of the tag on every datagram.
TAG_BYTES = 16
#: Bytes of each side's nonce.
NONCE_BYTES = 16
#: Bytes of a key written by :func:`write_key_file`.
NEW_KEY_BYTES = 32
#: Fewest hex digits a key file must hold.
MIN_KEY_HEX_DIGITS = 32
#: The psk both sides use without a key file (loopback only).
NO_KEY = b""

#: (hello label, session label) per protocol version.
_LABELS = {2: (b"MIHL v2 hello", b"MIHL v2 session"), 3: (b"MIHL v3 hello", b"MIHL v3 session")}


def _labels(version: int) -> tuple[bytes, bytes]:
    try:
        return _LABELS[version]
    except (KeyError, TypeError):
        raise ValueError(f"version: expected one of {sorted(_LABELS)}, got {version!r}") from None


def hello_key(psk: bytes, version: int = 2) -> bytes:
    """The key of protocol ``version`` that tags HELLO and WELCOME (and v3's RESTART), 32 bytes."""
    return hmac.new(psk, _labels(version)[0], hashlib.sha256).digest()


def session_key(psk: bytes, session: int, nonce_a: bytes, nonce_r: bytes, version: int = 2) -> bytes:
    """The key of protocol ``version`` that tags every COMMAND, STATE and BYE of one session (32 bytes).

    Raises ValueError for a nonce that is not :data:`NONCE_BYTES` long, a session outside u32 or
    an unknown version.
    """
    label = _labels(version)[1]
    if len(nonce_a) != NONCE_BYTES or len(nonce_r) != NONCE_BYTES:
        raise ValueError(f"nonces: expected {NONCE_BYTES} bytes each, got {len(nonce_a)} and {len(nonce_r)}")
    return hmac.new(psk, label + struct.pack("<I", session) + nonce_a + nonce_r, hashlib.sha256).digest()


def tag(key: bytes, body: bytes) -> bytes:
    """The 16-byte tag of ``body`` (header and payload)."""
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG_BYTES]


def tag_ok(key: bytes, body: bytes, received: bytes) -> bool:
    """Whether ``received`` is the tag of ``body`` (constant-time compare)."""
    return hmac.compare_digest(tag(key, body), received)


def new_nonce() -> bytes:
    return os.urandom(NONCE_BYTES)


def load_key(path: str | os.PathLike) -> bytes:
    """The pre-shared key in the key file ``path``.

    Raises:
        KeyFileError: the file is missing or unreadable; readable or writable by group or others
            (the message gives its mode and the fix); or not at least 32 hex digits.
    """
    path = Path(path)
    try:
        info = path.stat()
    except OSError as exc:
        raise KeyFileError(f"key file {path}: cannot read it: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(info.st_mode):
        raise KeyFileError(f"key file {path}: expected a regular file, got mode {stat.filemode(info.st_mode)}")
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"key file {path} has mode {mode:04o} ({stat.filemode(info.st_mode)}): it is readable or "
                           f"writable by group or others; expected 0600 or stricter (chmod 600 {path})")
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"key file {path}: cannot read it as ASCII text: {exc}") from exc
    digits = "".join("".join(line.split()) for line in text.splitlines() if not line.lstrip().startswith("#"))
    if len(digits) < MIN_KEY_HEX_DIGITS or len(digits) % 2:
        raise KeyFileError(f"key file {path}: expected an even number of at least {MIN_KEY_HEX_DIGITS} hex digits, "
                           f"got {len(digits)} characters (write one with 'python -m cosim hil-key {path}')")
    try:
        return bytes.fromhex(digits)
    except ValueError:
        raise KeyFileError(f"key file {path}: expected hex digits only (0-9, a-f), got other characters") from None


def git_work_tree(path: str | os.PathLike) -> Path | None:
    """The git work tree ``path`` lies in: the nearest folder above it holding a ``.git`` entry (a
    folder, or a linked work tree's file), or None. ``path`` itself need not exist."""
    folder = Path(path).expanduser().resolve().parent
    for candidate in (folder, *folder.parents):
        if (candidate / ".git").exists():
            return candidate
    return None


def _git_ignores(root: Path, path: Path) -> bool | None:
    """Whether git in ``root`` ignores ``path`` (``git check-ignore``); None when git cannot say."""
    git = shutil.which("git")
    if git is None:
        return None
    try:
        done = subprocess.run([git, "-C", str(root), "check-ignore", "-q", str(path)], capture_output=True,
                              timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return {0: True, 1: False}.get(done.returncode)  # 128: not a repository git can read


def refuse_work_tree(path: str | os.PathLike) -> None:
    """Raise KeyFileError when ``path`` lies in a git work tree, saying why and what to do.

    A key there is one ``git add .`` (or a ``.gitignore`` without its rule, or ``git add -f``)
    from a commit, and a committed key stays readable in the history wherever it is pushed.
    """
    path = Path(path)
    root = git_work_tree(path)
    if root is None:
        return
    ignored = _git_ignores(root, path.expanduser().resolve())
    if ignored:
        why = ("git ignores that path now, but one 'git add -f' or a .gitignore without that rule "
               "would commit the key")
    elif ignored is False:
        why = "git does not ignore that path: 'git add .' would commit the key"
    else:
        why = "'git add .' would commit the key unless the repository ignores that path"
    raise KeyFileError(f"key file {path} is inside the git work tree {root}: {why}, and a committed key stays in "
                       f"the history wherever it is pushed; expected a path outside any work tree (e.g. "
                       f"~/.config/tendon-mpc/hil.key or a temporary folder), or --force when this place is "
                       f"deliberate and git-ignored")


def write_key_file(path: str | os.PathLike, *, allow_work_tree: bool = False) -> Path:
    """Write a fresh 32-byte key (64 hex digits) to ``path``, created with mode 0600.

    Raises KeyFileError when ``path`` exists (a key is never overwritten: the other side may
    still use it), lies in a git work tree and ``allow_work_tree`` is false (see
    :func:`refuse_work_tree`), or cannot be created.
    """
    path = Path(path)
    if not allow_work_tree:
        refuse_work_tree(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyFileError(f"key file {path} exists already; expected a new path (a key is never overwritten)") \
            from None
    except OSError as exc:
        raise KeyFileError(f"key file {path}: cannot create it: {exc.strerror or exc}") from exc
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(f.fileno(), 0o600)  # the umask may only have removed bits; make it exactly 0600
        f.write(os.urandom(NEW_KEY_BYTES).hex() + "\n")
    return path


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IPv4 address) is a loopback address; False for anything else."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_key_or_loopback(psk: bytes | None, *, local: str, remote: str | None, who: str) -> bytes:
    """The psk to use: ``psk``, or :data:`NO_KEY` when there is none and both ends are loopback.

    ``local``/``remote``: this side's bound address and the peer's (None: any peer, as a robot
    listening for HELLOs). Raises HilConfigError when there is no key and an end is not loopback.
    """
    if psk is not None:
        return psk
    ends = [local] + ([remote] if remote is not None else [])
    if all(is_loopback(h) for h in ends):
        return NO_KEY
    where = f"{local}" + (f" <-> {remote}" if remote is not None else " (listening)")
    raise HilConfigError(f"{who}: no key file, but the link {where} is not loopback-only; an unauthenticated HIL "
                         f"link is allowed on loopback only: write a key with 'python -m cosim hil-key F' and give "
                         f"the same file to both sides (adapter parameter key_file, 'cosim emulate --key-file F')")
