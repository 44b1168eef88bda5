"""The documentation site builds with ``mkdocs build --strict``, its tutorials' commands run, and
the README stays a short entry point whose command table names every subcommand.

A tutorial marks each shell block a reader is meant to run with ``<!-- test -->`` on the line
before its fence; the blocks of one page run in order in one bash process (``set -e``), in a
workspace that looks like the repository to them: a copy of ``systems/`` with the session's FMUs
beside the system files, and ``build/fmus`` pointing at the session's FMUs.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.core.paths import REPO_ROOT

DOCS = REPO_ROOT / "docs"
PAGES = DOCS / "pages"
TUTORIALS = sorted((PAGES / "tutorials").glob("*.md"))
#: The port the tutorials write; each run replaces it by a free one (other runs may hold it).
TUTORIAL_PORT = "47810"
#: A page's blocks together; the slowest (the HIL page: a 2 s real-time run) takes ~15 s idle.
PAGE_TIMEOUT_S = 240
README_MAX_LINES = 250
_TEST_BLOCK = re.compile(r"^<!-- test -->\n```(?:bash|sh)\n(.*?)^```$", re.MULTILINE | re.DOTALL)


def test_block(text: str) -> list[str]:
    """The ``<!-- test -->``-marked shell blocks of a page, in order."""
    return _TEST_BLOCK.findall(text)


test_block.__test__ = False  # a helper, not a test


def test_the_marker_finds_only_marked_blocks():
    page = ("<!-- test -->\n```bash\necho one\n```\n\n```bash\necho unmarked\n```\n"
            "<!-- test -->\n```bash\necho two\necho three\n```\n")
    assert test_block(page) == ["echo one\n", "echo two\necho three\n"]


def test_the_site_builds_strict(tmp_path):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("material") is None:
        pytest.skip("mkdocs/mkdocs-material are not installed (pip install -e '.[dev]' installs them)")
    out = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(DOCS / "mkdocs.yml"),
                           "-d", str(out)], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stdout}\n{done.stderr}"
    for page in TUTORIALS:
        assert (out / "tutorials" / page.stem / "index.html").is_file(), page.name
    # The included reference pages carry the files they include, not an empty shell.
    for name in ("hil-protocol", "plant-interface", "architecture"):
        folder = "explanation" if name == "architecture" else "reference"
        html = (out / folder / name / "index.html").read_text(encoding="utf-8")
        phrase = _plain_phrase(DOCS / f"{name}.md")
        assert phrase in html, f"the site's {name} page lacks docs/{name}.md's {phrase!r}"
    variables = (out / "reference" / "variables" / "index.html").read_text(encoding="utf-8")
    assert "theta_cmd_R" in variables


def _plain_phrase(path: Path) -> str:
    """Six plain words in a row from a Markdown file's prose (rendered unchanged into HTML)."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.startswith(("#", "|", "    ", "```")):
            found = re.search(r"(?<![\w`*])(?:[A-Za-z]+ ){5}[A-Za-z]+(?![\w`*])", line)
            if found:
                return found.group(0)
    raise AssertionError(f"{path} has no line of six plain words")


def test_every_tutorial_has_runnable_blocks():
    assert {p.stem for p in TUTORIALS} >= {"first-run", "your-own-path", "hil-real-robot", "other-importers"}
    for page in TUTORIALS:
        assert test_block(page.read_text(encoding="utf-8")), f"{page.name} has no <!-- test --> block"


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _workspace(root: Path, fmus: Path) -> Path:
    """A folder the tutorials' commands see as the repository's root."""
    shutil.copytree(REPO_ROOT / "systems", root / "systems")
    for fmu in fmus.glob("*.fmu"):  # next to the system files: where a system looks first
        (root / "systems" / fmu.name).symlink_to(fmu)
    (root / "build").mkdir()
    (root / "build" / "fmus").symlink_to(fmus, target_is_directory=True)
    return root


@pytest.mark.parametrize("page", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_the_tutorials_commands_run(page, project_fmus, tmp_path):
    blocks = test_block(page.read_text(encoding="utf-8"))
    script = "set -euo pipefail\n" + "\n".join(blocks).replace(TUTORIAL_PORT, str(_free_udp_port()))
    work = _workspace(tmp_path / "repo", project_fmus)
    env = {**os.environ,
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")])),
           "TMPDIR": str(tmp_path)}
    # The page's `python` is this interpreter; its own session, so a background process it
    # leaves behind on a failure (the emulator) is ended with it.
    proc = subprocess.Popen(["bash", "-c", script], cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=PAGE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        output, _ = proc.communicate()
        pytest.fail(f"{page.name}: the commands took longer than {PAGE_TIMEOUT_S} s:\n{output[-4000:]}")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    assert proc.returncode == 0, f"{page.name}: a command failed (exit {proc.returncode}):\n{output[-6000:]}"


def _subcommands() -> set[str]:
    from cosim.cli import _parser

    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices)


def test_the_readme_is_short_and_its_command_table_complete():
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= README_MAX_LINES
    table = [line for line in text.splitlines() if line.startswith("| `python -m cosim ")]
    named = {line.split("`")[1].split()[3] for line in table}
    expected = _subcommands() | {"hil-check"}
    assert named >= expected, f"the README's command table lacks {sorted(expected - named)}"


def test_the_readmes_links_resolve():
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    targets = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t]
    assert targets, "the README links nothing"
    missing = [t for t in targets if t and not (REPO_ROOT / t).exists()]
    assert missing == [], f"the README links files that do not exist: {missing}"
