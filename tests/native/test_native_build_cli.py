"""``cosim build`` on a machine without a C compiler: the Python FMUs are built, the native one is
skipped with one line saying why (exit 0; both FMI versions' FMUs); ``cosim build --native`` fails with that line."""

from __future__ import annotations

import pytest

from cosim import cli, cli_commands
from cosim.packaging import native_fmu


@pytest.fixture
def no_compiler(monkeypatch):
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(native_fmu.shutil, "which", lambda name: None)


def test_build_without_a_compiler_builds_the_python_fmus_and_says_why_not_the_native_one(no_compiler, monkeypatch,
                                                                                          tmp_path, capsys):
    built = []
    monkeypatch.setattr(cli_commands, "_build_python", lambda args: built.append(args.out) or 0)
    assert cli.main(["build", "--out", str(tmp_path)]) == 0
    assert built == [tmp_path]
    out = capsys.readouterr().out
    assert out.strip() == "skipped TendonMpcNative.fmu and TendonMpcNative3.fmu: no C compiler found (cc, gcc; " \
                          "or set CC): TendonMpcNative.fmu is not built"
    assert not (tmp_path / "TendonMpcNative.fmu").exists()


def test_build_native_without_a_compiler_fails_naming_it(no_compiler, tmp_path, capsys):
    assert cli.main(["build", "--native", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "no C compiler found (cc, gcc; or set CC)" in err
    assert not (tmp_path / "TendonMpcNative.fmu").exists()
