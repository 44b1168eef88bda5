"""DAQP's vendored sources (cosim/packaging/daqp_source.py): complete, pinned, checked, no network."""

from __future__ import annotations

import re
import shutil
import tomllib

import pytest

from cosim.core.paths import REPO_ROOT
from cosim.packaging import daqp_source
from cosim.packaging.daqp_source import C_FILES, VENDOR_DIR, VERSION, DaqpSourceError, daqp_sources


def test_the_vendored_copy_is_complete_and_matches_its_digests():
    found = daqp_sources()
    assert [p.name for p in found.c_files] == list(C_FILES) and all(p.is_file() for p in found.c_files)
    assert (found.include_dirs[0] / "api.h").is_file()
    assert found.license.read_text().startswith("MIT License")
    # every vendored file is listed (nothing compiled in unchecked), and only the files named here
    listed = set(daqp_source.recorded_digests())
    on_disk = {p.relative_to(VENDOR_DIR).as_posix() for p in VENDOR_DIR.rglob("*") if p.is_file()}
    assert on_disk - listed == {"README.md", "SHA256SUMS"}
    assert listed == {"LICENSE", *(f"src/{c}" for c in C_FILES), *(f"include/{h.name}" for h in
                                                                    (VENDOR_DIR / "include").glob("*.h"))}


def test_the_vendored_version_is_the_python_packages_pin():
    deps = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"daqp=={VERSION}" in deps
    assert f"# DAQP {VERSION} (vendored)" in (VENDOR_DIR / "README.md").read_text()


def _copy(tmp_path):
    root = tmp_path / "daqp"
    shutil.copytree(VENDOR_DIR, root)
    return root


def test_an_edited_file_is_an_error_naming_it_and_both_digests(tmp_path):
    root = _copy(tmp_path)
    daqp_sources(root)  # the copy as it is passes
    path = root / "src" / "daqp.c"
    path.write_text(path.read_text() + "\n")  # one byte more
    with pytest.raises(DaqpSourceError, match=r"src/daqp\.c: sha256 expected [0-9a-f]{64}, found [0-9a-f]{64}"):
        daqp_sources(root)


def test_a_missing_or_unlisted_file_is_an_error(tmp_path):
    root = _copy(tmp_path)
    (root / "src" / "utils.c").unlink()
    with pytest.raises(DaqpSourceError, match=r"src/utils\.c is missing"):
        daqp_sources(root)
    root = _copy(tmp_path / "again")
    (root / "include" / "extra.h").write_text("#define X 1\n")
    with pytest.raises(DaqpSourceError, match=r"include/extra\.h is not listed"):
        daqp_sources(root)
    (root / "include" / "extra.h").unlink()
    (root / "SHA256SUMS").write_text("not a digest line\n")
    with pytest.raises(DaqpSourceError, match=r"SHA256SUMS line 1: expected '<sha256>  <path>'"):
        daqp_sources(root)


def test_the_build_fetches_nothing():
    """No package download is left in the build's code (it was pip download of the sdist)."""
    text = (REPO_ROOT / "cosim" / "packaging" / "daqp_source.py").read_text()
    assert not re.search(r"pip|urllib|subprocess|socket", text.split('"""', 2)[2])
