"""Training: the robust loss earns its place, the split, early stopping, bad data sets, train()."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch  # the dev extra pins it: a missing one is a failure, not a skip

from fmu_controller.errors import TrainingConfigError, TrainingDataError
from fmu_controller.torque_model import TorqueModel
from fmu_controller.torque_training import (
    TrainConfig, fit, load_dataset, rmse_per_motor, robust_scale, split_indices, train)
from plant_models import params as P

BOUNDS = np.asarray(P.THETA_MAX_RAD)
NOISE_MNM = np.array([0.028, 0.065, 0.037, 0.041, 0.048, 0.039])


def _true_torque(theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
    """A smooth stand-in for the drive: posture spring, smoothed Coulomb and viscous friction."""
    u = theta / BOUNDS
    u6 = np.concatenate([u, u[:, 4:]], axis=1)
    v6 = np.concatenate([theta_dot, theta_dot[:, 4:]], axis=1)
    tau = 0.3 * np.tanh(v6 / 4.0) + 0.02 * v6 + 0.6 * np.sin(1.5 * u6)
    tau[:, 1] += 0.2 * u[:, 2] * u[:, 1]
    return tau


def _data(n: int, seed: int, outlier_fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (n, 10), measured torques with noise and gross outliers (n, 6), clean torques (n, 6)."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-0.5, 0.5, (n, 5)) * BOUNDS
    theta_dot = rng.uniform(-10, 10, (n, 5))
    clean = _true_torque(theta, theta_dot)
    y = clean + rng.standard_normal(clean.shape) * NOISE_MNM
    hit = rng.random(clean.shape) < outlier_fraction
    y[hit] += rng.choice([-1.0, 1.0], hit.sum()) * rng.uniform(1.0, 3.0, hit.sum())  # sensor spikes
    return np.concatenate([theta, theta_dot], axis=1), np.clip(y, -4.2, 4.2), clean


# Small data, short fit: ~2-4 s per fit on the shared 2-core machine.
FAST = TrainConfig(max_epochs=60, patience=30, batch_size=50, learning_rate=2e-2, lr_final=1e-3)


def test_robust_loss_beats_mse_with_outliers() -> None:
    x, y, _ = _data(1000, seed=0, outlier_fraction=0.04)
    xv, yv, _ = _data(250, seed=1, outlier_fraction=0.04)
    x_test, _, clean_test = _data(600, seed=2, outlier_fraction=0.0)
    results = {}
    for loss in ("cauchy", "mse"):
        cfg = TrainConfig(**{**FAST.__dict__, "loss": loss})
        res = fit(x, y, xv, yv, seed=3, config=cfg)
        results[loss] = np.array(rmse_per_motor(res.model, x_test, clean_test))
    # on clean test data the robust fit is better on every motor, and clearly better overall
    assert np.all(results["cauchy"] < results["mse"]), results
    assert results["cauchy"].mean() < 0.5 * results["mse"].mean(), results


def test_fit_reaches_the_noise_floor_without_outliers_and_is_seeded() -> None:
    x, y, _ = _data(1000, seed=4, outlier_fraction=0.0)
    xv, yv, _ = _data(250, seed=5, outlier_fraction=0.0)
    a = fit(x, y, xv, yv, seed=9, config=FAST)
    short = TrainConfig(**{**FAST.__dict__, "max_epochs": 3})
    b, c = (fit(x, y, xv, yv, seed=9, config=short) for _ in range(2))
    np.testing.assert_array_equal(b.model.w2, c.model.w2)
    assert not np.array_equal(b.model.w2, fit(x, y, xv, yv, seed=10, config=short).model.w2)
    # the robust scale estimate recovers the sensor noise (within 30 %: a small, short fit)
    np.testing.assert_allclose(a.sigma_hat_mnm, NOISE_MNM, rtol=0.3)
    assert a.model.hidden == (10, 30) and len(a.best_epoch) == 6 and 1 <= min(a.best_epoch) <= a.epochs


def test_early_stopping_keeps_each_networks_best_epoch() -> None:
    # Pure-noise targets: validation never improves for long, so every network stops early.
    rng = np.random.default_rng(0)
    x = rng.standard_normal((400, 10))
    y = 0.05 * rng.standard_normal((400, 6))
    cfg = TrainConfig(max_epochs=400, patience=10, batch_size=100, loss="mse")
    res = fit(x, y, x[:100] + 0.1, 0.05 * rng.standard_normal((100, 6)), seed=1, config=cfg)
    assert res.epochs < 400
    assert all(res.epochs - b >= 10 for b in res.best_epoch)


def test_robust_scale_is_insensitive_to_outliers() -> None:
    rng = np.random.default_rng(1)
    r = rng.standard_normal((20000, 6)) * 0.05
    r[:1000] += 5.0  # 5 % gross outliers
    sigma = robust_scale(torch.as_tensor(r)).numpy()
    np.testing.assert_allclose(sigma, 0.05, rtol=0.1)
    assert np.all(r.std(axis=0) > 1.0)  # the plain std would be ruined


def test_split_is_seeded_disjoint_and_75_15_10() -> None:
    idx = split_indices(17442, (0.75, 0.15, 0.10), seed=4)
    sizes = {k: len(v) for k, v in idx.items()}
    assert sizes == {"train": 13082, "validation": 2616, "test": 1744}
    allidx = np.concatenate(list(idx.values()))
    assert len(np.unique(allidx)) == 17442 and allidx.min() == 0 and allidx.max() == 17441
    again = split_indices(17442, (0.75, 0.15, 0.10), seed=4)
    other = split_indices(17442, (0.75, 0.15, 0.10), seed=5)
    assert all(np.array_equal(idx[k], again[k]) for k in idx)
    assert not np.array_equal(idx["test"], other["test"])


def _save(path, x, y, **extra) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, theta=x[:, :5], theta_dot=x[:, 5:], tau_mnm=y, **extra)


def test_train_end_to_end_writes_a_model_and_reports_rmse(tmp_path) -> None:
    x, y, _ = _data(1000, seed=6, outlier_fraction=0.0)
    data = tmp_path / "data.npz"
    _save(data, x, y, metadata_json=np.array(json.dumps({"seed": 6, "source": "synthetic"})))
    out = tmp_path / "model.npz"
    report = train(data, out, seed=2, config=FAST)
    assert set(report.rmse_mnm) == {"train", "validation", "test"}
    assert report.n_samples == {"train": 750, "validation": 150, "test": 100}
    model = TorqueModel.load(out)
    assert model.metadata["data_metadata"]["source"] == "synthetic"
    assert model.metadata["rmse_mnm"]["test"] == pytest.approx(list(report.rmse_mnm["test"]))
    # near the noise floor on every split (a short fit on 750 samples: within 2x; the torque
    # spread is ~10x the noise, so an unfitted model would be far above)
    for split, rmse in report.rmse_mnm.items():
        assert len(rmse) == 6
        assert np.all(np.array(rmse) < 2.0 * NOISE_MNM), (split, rmse)
    assert np.all(y.std(axis=0) > 5 * NOISE_MNM)
    assert report.wall_time_s > 0 and json.dumps(report.as_dict())


def test_dataset_with_nan_names_file_and_key(tmp_path) -> None:
    x, y, _ = _data(50, seed=7, outlier_fraction=0.0)
    y[10, 3] = np.nan
    path = tmp_path / "nan_data.npz"
    _save(path, x, y)
    with pytest.raises(TrainingDataError, match=r"nan_data\.npz.*tau_mnm.*NaN"):
        load_dataset(path)
    with pytest.raises(TrainingDataError, match="nan_data.npz"):
        train(path, tmp_path / "m.npz", seed=0, config=FAST)
    assert not (tmp_path / "m.npz").exists()


def test_bad_dataset_files_name_the_problem(tmp_path) -> None:
    with pytest.raises(TrainingDataError, match="absent.npz"):
        load_dataset(tmp_path / "absent.npz")
    x, y, _ = _data(50, seed=8, outlier_fraction=0.0)
    p = tmp_path / "no_tau.npz"
    with open(p, "wb") as fh:
        np.savez(fh, theta=x[:, :5], theta_dot=x[:, 5:])
    with pytest.raises(TrainingDataError, match=r"no_tau\.npz.*tau_mnm"):
        load_dataset(p)
    p = tmp_path / "short.npz"
    _save(p, x, y[:40])
    with pytest.raises(TrainingDataError, match=r"short\.npz.*tau_mnm.*rows"):
        load_dataset(p)
    p = tmp_path / "wide.npz"
    _save(p, x, np.zeros((50, 5)))
    with pytest.raises(TrainingDataError, match=r"wide\.npz.*tau_mnm.*\(N, 6\)"):
        load_dataset(p)
    p = tmp_path / "broken.npz"
    p.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(TrainingDataError, match="broken.npz"):
        load_dataset(p)


@pytest.mark.parametrize("field,value", [("loss", "l2"), ("split", (0.8, 0.15, 0.1)), ("hidden", (10,)),
                                         ("max_epochs", 0), ("batch_size", 0), ("learning_rate", -1.0)])
def test_config_rejects_bad_values_naming_the_field(field: str, value) -> None:
    with pytest.raises(TrainingConfigError, match=field):
        TrainConfig(**{field: value})
