"""Key files (permissions, format, ``cosim hil-key``) and the documented key derivation."""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import shutil
import stat
import subprocess
import sys

import pytest

from cosim.hil import keys
from cosim.hil import protocol as P
from cosim.hil.errors import KeyFileError

REPO = __import__("pathlib").Path(__file__).resolve().parents[3]


def _doc_vector() -> dict[str, str]:
    text = (REPO / "docs" / "hil-protocol.md").read_text()
    block = text.split("### Test vector", 1)[1].split("```", 2)[1]
    return dict(re.findall(r"^(\w+)\s*=\s*([0-9a-f]+)\s*$", block, flags=re.M))


def test_the_documented_test_vector_is_what_the_code_computes():
    v = _doc_vector()
    psk, nonce_a, nonce_r = bytes.fromhex(v["psk"]), bytes.fromhex(v["nonce_a"]), bytes.fromhex(v["nonce_r"])
    session = int(v["session"], 16)
    assert keys.hello_key(psk).hex() == v["hello_key"]
    key = keys.session_key(psk, session, nonce_a, nonce_r)
    assert key.hex() == v["session_key"]
    bye = P.encode(P.Header(kind=P.Kind.BYE, session=session, seq=int(v["bye_seq"]),
                            stamp_ns=int(v["bye_stamp"])), P.Bye(), key)
    assert bye.hex() == v["bye"] and bye[-16:].hex() == v["bye_tag"]
    assert P.decode(bytes.fromhex(v["bye"]), lambda h: key).header.seq == 7


#: The version-3 vector (the v2 one's psk, session and nonces; v3 labels), computed once and pinned
#: here; docs/hil-protocol-v3-vectors.md carries the same values.
V3_VECTOR = {
    "hello_key": "26351e8b1c04d1678f37c1935e9b0de88ead2b367e368fd4f48e0381d6cc2b9e",
    "session_key": "19690c702db2dc09c1eba665268fc96ebf0e58f4125bb13f2a55ab3e35231811",
    "bye": "4d49484c03040000040302010700000015cd5b07000000001c62b2f3385d6ba3a30f625849c318a7",
}


def test_the_v3_test_vector_is_what_the_code_computes_and_differs_from_v2():
    v = _doc_vector()
    psk, nonce_a, nonce_r = bytes.fromhex(v["psk"]), bytes.fromhex(v["nonce_a"]), bytes.fromhex(v["nonce_r"])
    session = int(v["session"], 16)
    hello = keys.hello_key(psk, version=3)
    assert hello.hex() == V3_VECTOR["hello_key"]
    assert hello == hmac.new(psk, b"MIHL v3 hello", hashlib.sha256).digest()  # the label as the design writes it
    key = keys.session_key(psk, session, nonce_a, nonce_r, version=3)
    assert key.hex() == V3_VECTOR["session_key"]
    assert key == hmac.new(psk, b"MIHL v3 session" + bytes([4, 3, 2, 1]) + nonce_a + nonce_r, hashlib.sha256).digest()
    assert hello.hex() != v["hello_key"] and key.hex() != v["session_key"]  # domain separation
    bye = P.encode(P.Header(kind=P.Kind.BYE, session=session, seq=7, stamp_ns=123456789, version=3), P.Bye(), key)
    assert bye.hex() == V3_VECTOR["bye"] and bye[4] == 3
    message = P.decode(bye, lambda h: key, versions=(2, 3))
    assert message.header.version == 3 and message.header.seq == 7
    with pytest.raises(P.ProtocolError) as err:  # the v2 key of the same session does not authenticate it
        P.decode(bye, lambda h: bytes.fromhex(v["session_key"]), versions=(3,))
    assert err.value.reason == P.DropReason.BAD_TAG
    doc = (REPO / "docs" / "hil-protocol-v3-vectors.md").read_text()
    pinned = dict(re.findall(r"^(\w+)\s*=\s*([0-9a-f]+)\s*$", doc, flags=re.M))
    assert {k: pinned[k] for k in V3_VECTOR} == V3_VECTOR
    assert {k: pinned[k] for k in ("psk", "session", "nonce_a", "nonce_r")} == \
        {k: v[k] for k in ("psk", "session", "nonce_a", "nonce_r")}


def test_key_derivation_refuses_an_unknown_version():
    with pytest.raises(ValueError, match=r"version: expected one of \[2, 3\], got 4"):
        keys.hello_key(b"k" * 16, version=4)
    with pytest.raises(ValueError, match=r"version: expected one of \[2, 3\], got 1"):
        keys.session_key(b"k" * 16, 1, bytes(16), bytes(16), version=1)


def test_a_written_key_file_is_0600_and_loads_back(tmp_path):
    path = keys.write_key_file(tmp_path / "hil.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = keys.load_key(path)
    assert len(key) == 32 and path.read_text().strip() == key.hex()
    assert keys.load_key(keys.write_key_file(tmp_path / "other.key")) != key  # fresh every time
    with pytest.raises(KeyFileError, match=r"hil.key exists already; expected a new path"):
        keys.write_key_file(path)


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o602, 0o644])
def test_a_key_file_open_to_group_or_others_is_refused_naming_file_and_mode(tmp_path, mode):
    path = keys.write_key_file(tmp_path / "hil.key")
    os.chmod(path, mode)
    with pytest.raises(KeyFileError) as err:
        keys.load_key(path)
    assert str(err.value).startswith(f"key file {path} has mode {mode:04o}")
    assert "readable or writable by group or others; expected 0600 or stricter" in str(err.value)
    assert f"chmod 600 {path}" in str(err.value)
    os.chmod(path, 0o400)
    assert len(keys.load_key(path)) == 32  # stricter is fine


@pytest.mark.parametrize("text, needle", [
    ("00" * 15, "expected an even number of at least 32 hex digits, got 30"),
    ("0" * 33, "got 33"),
    ("zz" * 16, "expected hex digits only"),
])
def test_a_key_file_without_a_key_is_refused(tmp_path, text, needle):
    path = tmp_path / "k"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(KeyFileError, match=needle):
        keys.load_key(path)


def test_comments_and_whitespace_in_a_key_file_are_ignored_and_a_missing_one_is_named(tmp_path):
    path = tmp_path / "k"
    path.write_text("# lab robot 3\n0011 2233 4455 6677\n8899aabbccddeeff\n")
    path.chmod(0o600)
    assert keys.load_key(path) == bytes.fromhex("00112233445566778899aabbccddeeff")
    with pytest.raises(KeyFileError, match=rf"key file {tmp_path / 'nope'}: cannot read it"):
        keys.load_key(tmp_path / "nope")


def test_the_hil_key_command_writes_a_key_and_refuses_to_overwrite(tmp_path):
    path = tmp_path / "robot.key"
    cmd = [sys.executable, "-m", "cosim", "hil-key", str(path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(keys.load_key(path)) == 32
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert again.returncode == 2 and "exists already" in again.stderr


def test_the_emulator_refuses_an_open_key_file_at_start(tmp_path):
    path = keys.write_key_file(tmp_path / "robot.key")
    path.chmod(0o644)
    done = subprocess.run([sys.executable, "-m", "cosim", "emulate", "--port", "0", "--key-file", str(path)],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 2 and f"key file {path} has mode 0644" in done.stderr


def _git_repo(path):
    """A fresh git repository at ``path`` (``git init``); skip where git is not installed."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    subprocess.run(["git", "init", "-q", str(path)], check=True, capture_output=True, timeout=60)
    return path


def test_hil_key_refuses_a_path_in_a_git_work_tree_and_says_why(tmp_path):
    repo = _git_repo(tmp_path / "repo")
    (repo / "sub").mkdir()
    path = repo / "sub" / "robot.key"
    done = subprocess.run([sys.executable, "-m", "cosim", "hil-key", str(path)], capture_output=True, text=True,
                          timeout=60, cwd=REPO)
    assert done.returncode == 2 and not path.exists()
    msg = " ".join(done.stderr.split())
    assert f"key file {path} is inside the git work tree {repo}" in msg
    assert "git does not ignore that path: 'git add .' would commit the key" in msg and "--force" in msg
    (repo / ".gitignore").write_text("*.key\n")  # ignored now: refused all the same, and told so
    with pytest.raises(KeyFileError, match=r"git ignores that path now, but one 'git add -f'"):
        keys.write_key_file(path)
    assert not path.exists()


def test_hil_key_force_writes_in_a_work_tree_but_never_overwrites(tmp_path):
    repo = _git_repo(tmp_path / "repo")
    path = repo / "robot.key"
    cmd = [sys.executable, "-m", "cosim", "hil-key", str(path), "--force"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(keys.load_key(path)) == 32
    assert f"inside the git work tree {repo} (--force)" in done.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert again.returncode == 2 and "exists already" in again.stderr


def test_the_work_tree_is_found_from_any_depth_and_a_linked_one_by_its_git_file(tmp_path):
    assert keys.git_work_tree(tmp_path / "k.key") is None  # pytest's temporary folders are in no repository
    (tmp_path / "wt").mkdir()
    (tmp_path / "wt" / ".git").write_text("gitdir: /elsewhere/.git/worktrees/wt\n")  # as `git worktree add`
    assert keys.git_work_tree(tmp_path / "wt" / "a" / "b" / "k.key") == tmp_path / "wt"
    with pytest.raises(KeyFileError, match=rf"inside the git work tree {tmp_path / 'wt'}"):
        keys.write_key_file(tmp_path / "wt" / "k.key")
    assert keys.load_key(keys.write_key_file(tmp_path / "wt" / "k.key", allow_work_tree=True))


def test_the_project_ignores_key_files():
    if shutil.which("git") is None or keys.git_work_tree(REPO / "hil.key") is None:
        pytest.skip("not a git checkout")
    for name in ("hil.key", "results/hil_soak/hil.key", "lab/robot3.key"):
        done = subprocess.run(["git", "-C", str(REPO), "check-ignore", "-q", name], timeout=60)
        assert done.returncode == 0, f"{name} is not git-ignored"
