"""A sweep on a cluster whose worker shares no files with the client.

The worker runs the project installed from a wheel built from this tree, in a mount namespace
of its own (``unshare --user --mount``) where the client's sources, systems, FMU folder and
results folder are covered by empty tmpfs mounts: whatever it needs must travel with the task,
and whatever the client keeps must come back with the result.
"""

from __future__ import annotations

import gzip
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.core.paths import REPO_ROOT
from cosim.tools.sweep import RESULTS_CSV, load_sweep, run_sweep

HIDDEN_IN_REPO = ("cosim", "fmu_controller", "plant_models", "systems", "build", "sweeps")


def _namespaces_work() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "true"], capture_output=True)
    return probe.returncode == 0


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory) -> Path:
    """The project built into a wheel from a copy of this tree and installed into a folder of its own."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    for name in ("cosim", "fmu_controller", "plant_models"):
        shutil.copytree(REPO_ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "compiled"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO_ROOT / name, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(root / "dist"), str(src)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = (root / "dist").glob("*.whl")
    subprocess.run(pip + ["install", "--no-deps", "--target", str(root / "site"), str(wheel)], check=True,
                   capture_output=True, timeout=300)
    return root / "site"


def _start_worker(address: str, site: Path, home: Path, hidden: list[Path]) -> subprocess.Popen:
    mounts = " && ".join(f"mount -t tmpfs none '{p}'" for p in hidden if p.exists())
    script = f"{mounts} && exec '{sys.executable}' -m distributed.cli.dask_worker {address} --nthreads 1 " \
             f"--nworkers 1 --no-dashboard"
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONPATH": str(site), "HOME": str(home),
           "TENDON_MPC_CACHE_DIR": str(home / "cache")}
    return subprocess.Popen(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script], cwd=home,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


@pytest.mark.skipif(not _namespaces_work(), reason="unprivileged user and mount namespaces are not available")
def test_a_sweep_runs_on_a_worker_that_cannot_see_the_clients_files(tmp_path, tmp_path_factory, project_fmus,
                                                                     installed_wheel):
    from distributed import Client, LocalCluster

    out = tmp_path / "results"
    out.mkdir()
    sweep = out / "sweep.toml"
    sweep.write_text(f'system = "{(REPO_ROOT / "systems" / "test2.toml").as_posix()}"\nstop_time_s = 0.2\n'
                     "[grid]\n'controller.w_t' = [10.0, 100.0]\n")
    cfg = load_sweep(sweep, fmu_dir=project_fmus)
    home = tmp_path_factory.mktemp("worker_home")
    hidden = [REPO_ROOT / d for d in HIDDEN_IN_REPO] + [Path(project_fmus), out]
    with LocalCluster(n_workers=0, processes=True, dashboard_address=None, silence_logs=40) as cluster, \
            Client(cluster.scheduler_address) as client:
        worker = _start_worker(cluster.scheduler_address, installed_wheel, home, hidden)
        try:
            client.wait_for_workers(1, timeout=120)
            probe = [str(project_fmus / "TendonMpc.fmu"), str(sweep), str(REPO_ROOT / "systems" / "test2.toml")]
            # the isolation is real (os.path.exists travels by reference: the worker imports it)
            assert [list(client.run(os.path.exists, p).values()) for p in probe] == [[False]] * 3
            first = run_sweep(cfg, out, client=client, fmu_dir=project_fmus)
            again = run_sweep(cfg, out, client=client, fmu_dir=project_fmus)
        finally:
            os.killpg(worker.pid, 9)
            worker.wait()
    assert [r.status for r in first.results] == ["completed", "completed"], [r.error for r in first.results]
    assert all(r.worker["cosim"] == str(installed_wheel / "cosim") for r in first.results)
    for r in first.results:
        task_dir = out / "tasks" / r.key
        # the header, t = 0 and the 20 steps of 0.2 s
        rows = gzip.decompress((task_dir / "trajectory.csv.gz").read_bytes()).decode().splitlines()
        assert len(rows) == 1 + 1 + 20 and (task_dir / "summary.json").is_file() and (task_dir / "run.json").is_file()
        assert r.summary.steps == 20
    assert (out / RESULTS_CSV).is_file()
    cached = sorted(p.relative_to(home / "cache" / "sweep-files").as_posix()
                    for p in (home / "cache" / "sweep-files").glob("*/*"))
    assert sorted(c.split("/")[1] for c in cached) == ["MicroIgesPlant.fmu", "TendonMpc.fmu"]  # once each, by digest
    assert set(first.results[0].worker) == {"host", "cosim"}
    assert all(r.cached for r in again.results)  # resumed by key from the client's folder
