"""cosim.hil stands alone: it imports nothing else of cosim, and HilAdapter.fmu bundles only it,
so editing the rest of cosim never makes the master refuse the HIL FMU."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

from cosim.core.paths import REPO_ROOT


from cosim.core.bundles import read_bundle_manifest
HIL_MODULES = ("protocol", "messages", "keys", "errors", "link", "link_records", "link_transport", "spec", "emulator",
               "emulator_config", "emulator_summary", "emulated_plant", "fault_channel", "robot_session",
               "robot_driver", "robot_driver_v2", "robot_motion", "wire_layout")


def test_the_hil_package_imports_no_other_cosim_module():
    code = textwrap.dedent(f"""
        import sys
        for name in {HIL_MODULES!r}:
            __import__("cosim.hil." + name)
        print(sorted(m for m in sys.modules if m == "cosim" or m.startswith("cosim.")))
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert done.returncode == 0, done.stderr
    loaded = set(eval(done.stdout))  # noqa: S307 (our own child's repr of a list of names)
    assert loaded == {"cosim", "cosim.hil"} | {f"cosim.hil.{m}" for m in HIL_MODULES}


def test_the_adapter_fmu_bundles_cosim_hil_and_nothing_else_of_cosim(project_fmus):
    fmu = project_fmus / "HilAdapter.fmu"
    manifest = read_bundle_manifest(fmu)
    assert set(manifest.modules) == {"adapter_fmu", "cosim.hil", "plant_models"}
    assert manifest.script_module == "adapter_fmu"
    names = zipfile.ZipFile(fmu).namelist()
    under_cosim = {n.removeprefix("resources/cosim/") for n in names if n.startswith("resources/cosim/")}
    assert "__init__.py" in under_cosim and all(n == "__init__.py" or n.startswith("hil/") for n in under_cosim)
    assert "hil/adapter_fmu.py" not in under_cosim  # the script travels once, as the top-level module
    assert (REPO_ROOT / "cosim" / "__init__.py").read_text().strip() == "" or \
        "import" not in (REPO_ROOT / "cosim" / "__init__.py").read_text()  # import-light: nothing pulled along


def _tree_copy(dst: Path) -> Path:
    for pkg in ("cosim", "plant_models"):
        shutil.copytree(REPO_ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


_CHECK = textwrap.dedent("""
    import json, sys
    import cosim.core.master  # this tree's cosim, as a master process has it
    from cosim.core.errors import BundleConflictError
    from cosim.core.bundles import check_bundle_conflicts, read_bundle_manifest
    try:
        check_bundle_conflicts([("plant", read_bundle_manifest(sys.argv[1]))], {})
    except BundleConflictError as exc:
        print(json.dumps(str(exc)))
    else:
        print(json.dumps("ok"))
""")


def _check_in(tree: Path, fmu: Path) -> str:
    done = subprocess.run([sys.executable, "-c", _CHECK, str(fmu)], capture_output=True, text=True, timeout=120,
                          cwd=tree, env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_editing_another_cosim_module_keeps_the_fmu_acceptable_editing_cosim_hil_does_not(project_fmus, tmp_path):
    fmu = project_fmus / "HilAdapter.fmu"
    other = _tree_copy(tmp_path / "edited_master")
    with (other / "cosim" / "core" / "master.py").open("a") as f:
        f.write("\n# an edit elsewhere in cosim\n")
    with (other / "cosim" / "core" / "system.py").open("a") as f:
        f.write("\n# and another\n")
    assert _check_in(other, fmu) == "ok"
    hil = _tree_copy(tmp_path / "edited_hil")
    with (hil / "cosim" / "hil" / "link.py").open("a") as f:
        f.write("\n# an edit of the bundled code\n")
    message = _check_in(hil, fmu)  # the check still bites where it must: the FMU would run other code
    assert "module 'cosim.hil'" in message and "bundles a different version" in message
