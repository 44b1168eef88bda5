"""Table I and Fig. 4 of the paper for our learned torque model: RMSE per motor and split, and a plot.

Writes, into a results directory:

- ``table1.csv``: ``motor,rmse_train_mNm,rmse_validation_mNm,rmse_test_mNm,noise_floor_mNm``, one
  row per motor (TORQUE_NAMES order). The noise floor is the plant's torque-sensor noise std of
  that motor (what the data set's plant was run with, else the plant's defaults): no model of
  [theta, theta_dot] can get below it on noisy measurements.
- ``table1.md``: the same side by side with the paper's Table I, with the ratio test/noise and
  the part of the test error the noise does not explain, sqrt(rmse² − noise²) (model error plus
  what a [theta, theta_dot] model cannot see, chiefly the plant's friction hysteresis).
- ``fig4_torque_fit.png``: predicted vs measured torque of each motor on a subset of the test set.

The RMSEs are recomputed from the model file and the data set, with the split the model's
metadata records (seed and fractions), so the report does not depend on a training session.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from fmu_controller.torque_model import TorqueModel
from fmu_controller.torque_training import SPLITS, load_dataset, rmse_per_motor, split_indices
from plant_models import params as P

log = logging.getLogger(__name__)

#: The paper's Table I (RMSE in mN·m per motor 1..6 = R, e1, e2, W, j1, j2).
PAPER_TABLE1_MNM: Mapping[str, tuple[float, ...]] = {
    "train": (0.028, 0.063, 0.037, 0.040, 0.049, 0.039),
    "validation": (0.029, 0.064, 0.039, 0.040, 0.049, 0.038),
    "test": (0.028, 0.065, 0.037, 0.041, 0.048, 0.039),
}
TABLE1_COLUMNS = ("motor", "rmse_train_mNm", "rmse_validation_mNm", "rmse_test_mNm", "noise_floor_mNm")


@dataclass(frozen=True, kw_only=True)
class TorqueReport:
    """RMSE per split per motor (mN·m), the noise floor per motor, and the files written."""

    rmse_mnm: Mapping[str, tuple[float, ...]]
    noise_floor_mnm: tuple[float, ...]
    table_csv: Path
    table_md: Path
    figure: Path

    @property
    def test_over_noise(self) -> tuple[float, ...]:
        return tuple(r / n if n > 0 else math.inf for r, n in zip(self.rmse_mnm["test"], self.noise_floor_mnm))


def noise_floor_mnm(data_metadata: Mapping[str, Any]) -> tuple[float, ...]:
    """Torque-sensor noise std per motor, mN·m, of the plant that produced a data set.

    From the data set's recorded plant parameters (``tau_noise_std_mnm`` × ``tau_noise_scale``),
    else the plant's defaults.
    """
    params = data_metadata.get("plant_parameters") if isinstance(data_metadata, Mapping) else None
    if not params:
        from plant_models.plant_params import PlantParams

        defaults = PlantParams()
        params = {"tau_noise_std_mnm": defaults.tau_noise_std_mnm, "tau_noise_scale": defaults.tau_noise_scale}
    scale = float(params.get("tau_noise_scale", 1.0))
    return tuple(float(s) * scale for s in params["tau_noise_std_mnm"])


def _split_of(model: TorqueModel, n: int) -> dict[str, np.ndarray]:
    meta = model.metadata
    if "seed" not in meta or "split" not in meta:
        raise ValueError("model metadata: expected 'seed' and 'split' (a model written by torque_training.train), "
                         f"got keys {sorted(meta)}")
    return split_indices(n, tuple(meta["split"]), int(meta["seed"]))


def write_table1(rmse_mnm: Mapping[str, Sequence[float]], noise: Sequence[float], out_dir: Path) -> tuple[Path, Path]:
    """Write table1.csv and table1.md (side by side with the paper) into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / "table1.csv", out_dir / "table1.md"
    lines = [",".join(TABLE1_COLUMNS)]
    for i, name in enumerate(P.TORQUE_NAMES):
        lines.append(",".join([name] + [f"{rmse_mnm[s][i]:.4f}" for s in SPLITS] + [f"{noise[i]:.4f}"]))
    csv_path.write_text("\n".join(lines) + "\n")

    md = ["# Table I: RMSE of the learned torque models (mN·m)", "",
          "Ours: six 10-10-30-1 networks (tanh hidden layers, sigmoid output scaled to ±4.3 mN·m), "
          "Cauchy M-estimator loss, 75/15/10 split, on the simulated plant's excitation data. "
          "Noise floor: the plant's torque-sensor noise std (set to the paper's test RMSE). "
          "Unexplained: sqrt(test² − noise²), the test error the sensor noise does not account for.", "",
          "| motor | ours train | ours validation | ours test | noise floor | test / noise | unexplained "
          "| paper train | paper validation | paper test |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for i, name in enumerate(P.TORQUE_NAMES):
        test, nf = rmse_mnm["test"][i], noise[i]
        ratio = test / nf if nf > 0 else math.inf
        unexplained = math.sqrt(max(test ** 2 - nf ** 2, 0.0))
        md.append(f"| {i + 1} ({name}) | {rmse_mnm['train'][i]:.4f} | {rmse_mnm['validation'][i]:.4f} | {test:.4f} "
                  f"| {nf:.4f} | {ratio:.2f} | {unexplained:.4f} | {PAPER_TABLE1_MNM['train'][i]:.3f} "
                  f"| {PAPER_TABLE1_MNM['validation'][i]:.3f} | {PAPER_TABLE1_MNM['test'][i]:.3f} |")
    md_path.write_text("\n".join(md) + "\n")
    return csv_path, md_path


def plot_fit(model: TorqueModel, x: np.ndarray, y: np.ndarray, path: Path, *, n_show: int = 300) -> Path:
    """Fig. 4-style plot: measured and predicted torque (mN·m) per motor over test samples."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    x, y = x[:n_show], y[:n_show]
    pred = model.evaluate(x[:, :P.N_MOTORS], x[:, P.N_MOTORS:])
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for i, ax in enumerate(axes.T.ravel()):
        ax.plot(y[:, i], lw=0.8, label="measured")
        ax.plot(pred[:, i], lw=0.8, label="learned model")
        ax.set_title(f"motor {i + 1} ({P.TORQUE_NAMES[i]})", fontsize=9)
        ax.set_ylabel("torque [mN·m]")
        ax.grid(True, lw=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("test sample (time order)")
    fig.suptitle("Learned torque model on a subset of the test set")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def make_report(data_path: str | Path, model_path: str | Path, out_dir: str | Path) -> TorqueReport:
    """Recompute Table I for the model on the data set and write table1.csv/.md and the Fig. 4 plot.

    Raises TrainingDataError / TorqueModelFileError for a bad data set or model file, and
    ValueError if the model's metadata lacks its split.
    """
    out_dir = Path(out_dir)
    data = load_dataset(data_path)
    model = TorqueModel.load(model_path)
    x, y = data.inputs, data.tau_mnm
    idx = _split_of(model, data.n_samples)
    rmse = {s: rmse_per_motor(model, x[i], y[i]) for s, i in idx.items()}
    noise = noise_floor_mnm(data.metadata)
    csv_path, md_path = write_table1(rmse, noise, out_dir)
    fig = plot_fit(model, x[idx["test"]], y[idx["test"]], out_dir / "fig4_torque_fit.png")
    report = TorqueReport(rmse_mnm=rmse, noise_floor_mnm=noise, table_csv=csv_path, table_md=md_path, figure=fig)
    log.info("Table I test RMSE / noise floor: %s", json.dumps([round(r, 2) for r in report.test_over_noise]))
    return report


def train_and_report(data_path: str | Path, model_path: str | Path, out_dir: str | Path, *, seed: int = 0,
                     config: Any = None) -> tuple[Any, TorqueReport]:
    """Train on the data set (torque_training.train), write the model, then :func:`make_report`.

    Returns (TrainReport, TorqueReport); the training wall time is ``TrainReport.wall_time_s``.
    """
    from fmu_controller.torque_training import TrainConfig, train

    train_report = train(data_path, model_path, seed, config if config is not None else TrainConfig())
    log.info("training took %.1f s (%d epochs)", train_report.wall_time_s, train_report.epochs)
    return train_report, make_report(data_path, model_path, out_dir)
