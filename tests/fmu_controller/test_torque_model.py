"""The runtime torque model: evaluators against torch, exact Jacobians, casadi, bounds, files."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch  # the dev extra pins it: a missing one is a failure, not a skip

from fmu_controller.errors import TorqueModelFileError, TorqueModelInputError
from fmu_controller.torque_model import FORMAT_VERSION, TorqueModel, default_model_path
from fmu_controller.torque_training import BatchedTorqueNets
from plant_models import params as P

BOUNDS = np.asarray(P.THETA_MAX_RAD)


def _points(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """States across the operating range: positions within the bounds, velocities ±20 rad/s."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, 5)) * BOUNDS, rng.uniform(-20, 20, (n, 5))


@pytest.fixture(scope="module")
def model() -> TorqueModel:
    return TorqueModel.random(7)


def test_evaluate_equals_torch_forward(model: TorqueModel) -> None:
    theta, theta_dot = _points(200)
    net = BatchedTorqueNets.from_model(model)
    with torch.no_grad():
        ref = net(torch.as_tensor(np.concatenate([theta, theta_dot], axis=1))).numpy()
    np.testing.assert_allclose(model.evaluate(theta, theta_dot), ref, rtol=0, atol=1e-9)
    # batched over several leading axes, and a single point
    out = model.evaluate(theta.reshape(4, 50, 5), theta_dot.reshape(4, 50, 5))
    assert out.shape == (4, 50, 6)
    np.testing.assert_allclose(out.reshape(200, 6), ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(model.evaluate(theta[3], theta_dot[3]), ref[3], rtol=0, atol=1e-9)
    # the variation must be real, or the comparison would prove nothing
    assert ref.std(axis=0).min() > 0.05


def test_jacobians_equal_autograd(model: TorqueModel) -> None:
    theta, theta_dot = _points(8, seed=2)
    net = BatchedTorqueNets.from_model(model)
    for th, thd in zip(theta, theta_dot):
        x = torch.as_tensor(np.concatenate([th, thd]))
        jac = torch.autograd.functional.jacobian(lambda v: net(v[None])[0], x).numpy()  # (6, 10)
        tau, m_p, m_v = model.linearize(th, thd)
        np.testing.assert_allclose(m_p, jac[:, :5], rtol=0, atol=1e-8)
        np.testing.assert_allclose(m_v, jac[:, 5:], rtol=0, atol=1e-8)
        np.testing.assert_allclose(tau, model.evaluate(th, thd), rtol=0, atol=1e-12)
        assert np.abs(jac).max() > 1e-3


def test_jacobians_equal_central_differences(model: TorqueModel) -> None:
    # Step 1e-5 of each input's scale; the central-difference error is O(h²·|f'''|) < 1e-7 here,
    # so 1e-6 (relative to the largest entry, floored at 1e-6 absolute) is a tight, safe bound.
    theta, theta_dot = _points(5, seed=3)
    scale = np.concatenate([BOUNDS, np.full(5, 20.0)])
    for th, thd in zip(theta, theta_dot):
        x = np.concatenate([th, thd])
        fd = np.empty((6, 10))
        for i in range(10):
            h = 1e-5 * scale[i]
            xp, xm = x.copy(), x.copy()
            xp[i] += h
            xm[i] -= h
            fd[:, i] = (model.evaluate(xp[:5], xp[5:]) - model.evaluate(xm[:5], xm[5:])) / (2 * h)
        _, m_p, m_v = model.linearize(th, thd)
        jac = np.hstack([m_p, m_v])
        assert np.abs(jac - fd).max() <= max(1e-6, 1e-6 * np.abs(jac).max())


def test_batched_linearize_equals_pointwise(model: TorqueModel) -> None:
    theta, theta_dot = _points(12, seed=4)
    tau, m_p, m_v = model.linearize(theta.reshape(3, 4, 5), theta_dot.reshape(3, 4, 5))
    assert tau.shape == (3, 4, 6) and m_p.shape == (3, 4, 6, 5) and m_v.shape == (3, 4, 6, 5)
    for k in range(12):
        t1, p1, v1 = model.linearize(theta[k], theta_dot[k])
        np.testing.assert_allclose(tau.reshape(12, 6)[k], t1, atol=1e-12)
        np.testing.assert_allclose(m_p.reshape(12, 6, 5)[k], p1, atol=1e-12)
        np.testing.assert_allclose(m_v.reshape(12, 6, 5)[k], v1, atol=1e-12)
    # a velocity row broadcast against many positions
    t2, _, _ = model.linearize(theta, theta_dot[0])
    np.testing.assert_allclose(t2, model.evaluate(theta, np.broadcast_to(theta_dot[0], theta.shape)), atol=1e-12)


@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_casadi_expression_equals_numpy(model: TorqueModel, kind: str) -> None:
    sym = ca.SX if kind == "SX" else ca.MX
    th, thd = sym.sym("th", 5), sym.sym("thd", 5)
    expr = model.casadi(th, thd)
    assert expr.shape == (6, 1)
    f = ca.Function("f", [th, thd], [expr, ca.jacobian(expr, th), ca.jacobian(expr, thd)])
    theta, theta_dot = _points(6, seed=5)
    for a, b in zip(theta, theta_dot):
        tau_c, jp_c, jv_c = (np.array(v) for v in f(a, b))
        tau, m_p, m_v = model.linearize(a, b)
        np.testing.assert_allclose(tau_c.ravel(), tau, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jp_c, m_p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jv_c, m_v, rtol=0, atol=1e-12)
    fn = model.casadi_function()
    np.testing.assert_allclose(np.array(fn(theta[0], theta_dot[0])).ravel(), model.evaluate(theta[0], theta_dot[0]),
                               atol=1e-12)


@pytest.mark.parametrize("magnitude", [1e3, 1e6, 1e12])
def test_outputs_stay_within_the_motor_limit_far_outside_the_range(magnitude: float) -> None:
    rng = np.random.default_rng(11)
    for seed in range(3):
        m = TorqueModel.random(seed)
        theta = rng.choice([-1.0, 1.0], (64, 5)) * magnitude * rng.uniform(0.5, 1.0, (64, 5))
        theta_dot = rng.choice([-1.0, 1.0], (64, 5)) * magnitude
        tau, m_p, m_v = m.linearize(theta, theta_dot)
        assert np.all(np.isfinite(tau)) and np.all(np.isfinite(m_p)) and np.all(np.isfinite(m_v))
        assert np.abs(tau).max() <= P.TAU_MOTOR_MAX_MNM
        assert np.abs(m.evaluate(theta, theta_dot)).max() <= P.TAU_MOTOR_MAX_MNM


def test_output_bound_is_reached_only_asymptotically() -> None:
    # Large output weights drive z far out: the torque approaches ±tau_max but never passes it.
    m = TorqueModel.random(3)
    big = TorqueModel(w1=m.w1, b1=m.b1, w2=m.w2, b2=m.b2, w3=100.0 * m.w3, b3=m.b3,
                      input_mean=m.input_mean, input_std=m.input_std)
    theta, theta_dot = _points(500, seed=6)
    tau = big.evaluate(theta, theta_dot)
    assert np.abs(tau).max() <= P.TAU_MOTOR_MAX_MNM
    assert np.abs(tau).max() > 0.99 * P.TAU_MOTOR_MAX_MNM


def test_save_load_round_trip(tmp_path, model: TorqueModel) -> None:
    path = tmp_path / "sub" / "model.bin"  # any name: save must not append ".npz"
    model.save(path)
    assert path.is_file()
    back = TorqueModel.load(path)
    theta, theta_dot = _points(20, seed=8)
    np.testing.assert_array_equal(back.evaluate(theta, theta_dot), model.evaluate(theta, theta_dot))
    assert back.metadata == model.metadata and back.tau_max_mnm == model.tau_max_mnm
    assert back.hidden == (10, 30)
    with np.load(path) as npz:
        assert int(npz["format_version"]) == FORMAT_VERSION
        np.testing.assert_array_equal(npz["input_std"], model.input_std)


def test_load_missing_file_names_it(tmp_path) -> None:
    path = tmp_path / "nope.npz"
    with pytest.raises(TorqueModelFileError, match="nope.npz"):
        TorqueModel.load(path)


def test_load_truncated_file_names_it(tmp_path, model: TorqueModel) -> None:
    path = model.save(tmp_path / "whole.npz")
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(TorqueModelFileError, match=r"cut\.npz.*(readable|truncated)"):
        TorqueModel.load(cut)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip archive at all")
    with pytest.raises(TorqueModelFileError, match="garbage.npz"):
        TorqueModel.load(garbage)


def _write(path, model: TorqueModel, **replace) -> None:
    arrays = {k: getattr(model, k) for k in ("w1", "b1", "w2", "b2", "w3", "b3", "input_mean", "input_std")}
    arrays.update(format_version=np.array(FORMAT_VERSION), tau_max_mnm=np.array(4.3), metadata_json=np.array("{}"))
    arrays.update(replace)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def test_load_wrong_shapes_or_keys_names_file_and_key(tmp_path, model: TorqueModel) -> None:
    cases = {
        "w2": dict(w2=np.zeros((6, 30, 9))),
        "input_std": dict(input_std=np.ones(9)),
        "b3": dict(b3=np.zeros(5)),
        "missing": dict(w3=None),
        "format_version": dict(format_version=np.array(FORMAT_VERSION + 1)),
        "finite": dict(b1=np.full((6, 10), np.nan)),
    }
    for what, replace in cases.items():
        path = tmp_path / f"bad_{what}.npz"
        _write(path, model, **replace)
        with pytest.raises(TorqueModelFileError) as info:
            TorqueModel.load(path)
        msg = str(info.value)
        assert path.name in msg and what in msg, msg


def test_constructor_and_inputs_are_checked(model: TorqueModel) -> None:
    with pytest.raises(TorqueModelInputError, match="input_std"):
        TorqueModel(w1=model.w1, b1=model.b1, w2=model.w2, b2=model.b2, w3=model.w3, b3=model.b3,
                    input_mean=model.input_mean, input_std=np.zeros(10))
    with pytest.raises(TorqueModelInputError, match="tau_max_mnm"):
        TorqueModel(w1=model.w1, b1=model.b1, w2=model.w2, b2=model.b2, w3=model.w3, b3=model.b3,
                    input_mean=model.input_mean, input_std=model.input_std, tau_max_mnm=-1.0)
    with pytest.raises(TorqueModelInputError, match="theta"):
        model.evaluate(np.zeros(4), np.zeros(5))
    with pytest.raises(TorqueModelInputError, match="theta"):
        model.linearize(np.zeros((3, 5)), np.zeros((3, 6)))
    assert not model.w1.flags.writeable  # the frozen model cannot be changed through its arrays


def test_random_is_seeded_and_moderate() -> None:
    a, b, c = TorqueModel.random(5), TorqueModel.random(5), TorqueModel.random(6)
    np.testing.assert_array_equal(a.w2, b.w2)
    assert not np.array_equal(a.w2, c.w2)
    theta, theta_dot = _points(300, seed=9)
    tau = a.evaluate(theta, theta_dot)
    assert 0.05 < np.abs(tau).mean() < 2.0  # varies, and sits well inside the 4.3 mN.m limit
    assert TorqueModel.random(1, hidden=(4, 6)).hidden == (4, 6)


def test_shipped_default_model_loads_and_is_bounded() -> None:
    m = TorqueModel.load(default_model_path())
    assert m.hidden == (10, 30) and m.tau_max_mnm == P.TAU_MOTOR_MAX_MNM
    assert set(m.metadata["rmse_mnm"]) == {"train", "validation", "test"}
    theta, theta_dot = _points(100, seed=10)
    assert np.abs(m.evaluate(theta, theta_dot)).max() <= P.TAU_MOTOR_MAX_MNM
