"""nm_torque.c and nm_npz.c against fmu_controller/torque_model.py and torque_networks_compiled.py.

The native library compiles the same C (fmu_controller/c_sources) that CompiledTorqueNetworks
runs, so their numbers are held equal bit for bit; the numpy TorqueModel to 1e-12.
"""

from __future__ import annotations

import ctypes
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from fmu_controller.errors import TorqueModelFileError
from fmu_controller.torque_model import DEFAULT_HIDDEN, TorqueModel, default_model_path
from fmu_controller.torque_networks_compiled import C_SOURCES_DIR, CompiledTorqueNetworks, weight_vector
from tests.native.c_types import ctypes_struct
from tests.native.native_lib import build_library, ptr

NM, NT = 5, 6


NmTorqueModel = ctypes_struct("nm_torque_model")


def _build(out: Path, name: str, hidden: tuple[int, int] | None = None) -> ctypes.CDLL:
    flags = ("-O2",) if hidden is None else ("-O2", f"-DNM_TORQUE_H1={hidden[0]}", f"-DNM_TORQUE_H2={hidden[1]}")
    lib = build_library(out, ["nm_torque.c", "nm_npz.c"], name=name, include=[C_SOURCES_DIR], flags=flags)
    dp, mp = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(NmTorqueModel)
    lib.nm_torque_load.argtypes = [ctypes.c_char_p, mp, ctypes.c_char_p, ctypes.c_size_t]
    lib.nm_torque_free.argtypes = [mp]
    lib.nm_torque_linearize.argtypes = [mp, dp, dp, dp, dp, dp]
    lib.nm_torque_plan.argtypes = [mp, ctypes.c_int, dp, dp, dp]
    return lib


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("torque"), "torque")


class Loaded:
    """A model loaded by the C, freed with the object."""

    def __init__(self, lib, path):
        self.lib, self.model = lib, NmTorqueModel()
        err = ctypes.create_string_buffer(512)
        self.ok = bool(lib.nm_torque_load(str(path).encode(), ctypes.byref(self.model), err, 512))
        self.message = err.value.decode()

    def weights(self) -> np.ndarray:
        return np.ctypeslib.as_array(self.model.w, (self.model.nw,)).copy()

    def linearize(self, theta, v):
        theta, v = np.ascontiguousarray(theta, dtype=float), np.ascontiguousarray(v, dtype=float)
        tau, mp, mv = np.empty(NT), np.empty((NT, NM)), np.empty((NT, NM))
        self.lib.nm_torque_linearize(ctypes.byref(self.model), ptr(theta), ptr(v), ptr(tau), ptr(mp), ptr(mv))
        return tau, mp, mv

    def plan(self, theta, v):
        theta, v = np.ascontiguousarray(theta, dtype=float), np.ascontiguousarray(v, dtype=float)
        tau = np.full((theta.shape[0], NT), -123.0)
        self.lib.nm_torque_plan(ctypes.byref(self.model), theta.shape[0], ptr(theta), ptr(v), ptr(tau))
        return tau

    def __del__(self):
        if self.ok:
            self.lib.nm_torque_free(ctypes.byref(self.model))


class Given(Loaded):
    """A C model holding Python's weight vector (the networks checked apart from the loading)."""

    def __init__(self, lib, model: TorqueModel):
        self.lib, self.ok, self.message = lib, False, ""
        w = weight_vector(model)
        # nm_torque.c writes a call's state behind the weights (its STATE_ROOM: 2 x 5 x 10 points)
        self._w = np.concatenate([w, np.zeros(100)])
        h1, h2 = model.hidden
        self.model = NmTorqueModel(h1=h1, h2=h2, nw=w.size, w=ptr(self._w), tau_max_mnm=model.tau_max_mnm)


def folded_bias_mask(h1: int, h2: int) -> np.ndarray:
    """Entries of the weight vector that are b1 - w1s @ input_mean (numpy sums those through BLAS)."""
    net = h1 * 10 + h1 + h2 * h1 + h2 + h2 + 1
    mask = np.zeros(6 * net + 1, dtype=bool)
    for n in range(6):
        mask[n * net + h1 * 10:n * net + h1 * 10 + h1] = True
    return mask


def check_weights(got: np.ndarray, expected: np.ndarray, hidden: tuple[int, int]) -> float:
    """Exact but for the folded layer-1 bias, there within 1e-14 of the largest entry."""
    mask = folded_bias_mask(*hidden)
    assert got.shape == expected.shape
    assert np.array_equal(got[~mask], expected[~mask])
    worst = float(np.max(np.abs(got[mask] - expected[mask])))
    assert worst <= 1e-14 * float(np.max(np.abs(expected[mask])))
    return worst


def random_states(seed: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Inside and far outside the training range, zero velocities, and NaN / inf entries."""
    rng = np.random.default_rng(seed)
    bounds = np.array([280.0, 55.0, 47.0, 74.0, 74.0])
    theta = rng.uniform(-1.2, 1.2, (count, NM)) * bounds
    v = rng.normal(0.0, 5.0, (count, NM))
    v[::5] = 0.0
    theta[3] *= 1e6
    v[4] = 1e300
    theta[6, 2], v[7, 0], theta[8, 4], v[9, 1] = np.nan, np.inf, -np.inf, np.nan
    theta[10] = 0.0
    return theta, v


def same_or_close(c, p, rel):
    c, p = np.asarray(c), np.asarray(p)
    assert np.array_equal(np.isnan(c), np.isnan(p))
    ok = ~np.isnan(p)
    scale = max(float(np.max(np.abs(p[ok]), initial=0.0)), 1e-300)
    diff = float(np.max(np.abs(c[ok] - p[ok]), initial=0.0))
    assert diff <= rel * scale, (diff, scale)
    return diff / scale


@pytest.fixture(scope="module")
def shipped(lib):
    loaded = Loaded(lib, default_model_path())
    assert loaded.ok, loaded.message
    return loaded, TorqueModel.load(default_model_path())


def test_weight_vector_is_pythons(shipped):
    loaded, model = shipped
    expected = weight_vector(model)
    assert (loaded.model.h1, loaded.model.h2) == model.hidden == DEFAULT_HIDDEN
    assert loaded.model.nw == expected.size and loaded.model.tau_max_mnm == model.tau_max_mnm
    got = loaded.weights()
    worst = check_weights(got, expected, model.hidden)
    print(f"weight vector: {np.count_nonzero(got != expected)} of {got.size} entries differ (folded bias), "
          f"worst {worst:.3g}")


def test_linearize_equals_the_compiled_networks(shipped):
    loaded, model = shipped
    compiled = CompiledTorqueNetworks(model, 10)
    assert compiled.compiled
    given = Given(loaded.lib, model)
    theta, v = random_states(3, 300)
    worst = worst_loaded = 0.0
    for t, w in zip(theta, v):
        tau_c, mp_c, mv_c = given.linearize(t, w)
        tau_p, mp_p, mv_p = (a.copy() for a in compiled.linearize(t, w))
        for c, p in ((tau_c, tau_p), (mp_c, mp_p), (mv_c, mv_p)):
            assert np.array_equal(c, p, equal_nan=True)
        for c, p in zip(loaded.linearize(t, w), (tau_p, mp_p, mv_p)):
            worst_loaded = max(worst_loaded, same_or_close(c, p, 1e-12))
        if np.all(np.isfinite(t)) and np.all(np.isfinite(w)):
            tau_n, mp_n, mv_n = model.linearize(t, w)  # numpy: another summation order
            worst = max(worst, same_or_close(tau_c, tau_n, 1e-12), same_or_close(mp_c, mp_n, 1e-12),
                        same_or_close(mv_c, mv_n, 1e-12))
    print(f"linearize: bitwise the compiled networks' on their weights; from the loaded file within "
          f"{worst_loaded:.3g}; worst relative to numpy {worst:.3g}")


@pytest.mark.parametrize("n", [1, 7, 10, 20, 30, 33])
def test_plan_equals_the_compiled_networks(shipped, n):
    loaded, model = shipped
    compiled = CompiledTorqueNetworks(model, n)
    theta, v = random_states(n, 40)
    theta, v = theta[:n].copy(), v[:n].copy()
    expected = compiled.evaluate_plan(theta, v).copy()
    assert np.array_equal(Given(loaded.lib, model).plan(theta, v), expected, equal_nan=True)
    got = loaded.plan(theta, v)
    worst_loaded = same_or_close(got, expected, 1e-12)
    fin = np.all(np.isfinite(theta), axis=1) & np.all(np.isfinite(v), axis=1)
    worst = same_or_close(got[fin], model.evaluate(theta[fin], v[fin]), 1e-12)
    print(f"plan n={n}: bitwise the compiled networks' on their weights; from the file within {worst_loaded:.3g}; "
          f"worst relative to numpy {worst:.3g}")


def test_a_random_model_file_follows_python(lib, tmp_path):
    model = TorqueModel.random(5)
    model = TorqueModel(w1=model.w1, b1=model.b1, w2=model.w2, b2=model.b2, w3=model.w3, b3=model.b3,
                        input_mean=np.linspace(-3.0, 2.0, 10), input_std=model.input_std * 0.7, tau_max_mnm=2.5)
    path = model.save(tmp_path / "random.npz")
    loaded = Loaded(lib, path)
    assert loaded.ok, loaded.message
    check_weights(loaded.weights(), weight_vector(model), model.hidden)
    theta, v = random_states(9, 20)
    tau_c = loaded.plan(theta, v)
    same_or_close(tau_c, CompiledTorqueNetworks(model, 20).evaluate_plan(theta, v), 1e-12)
    # Another model's weights would not give these torques.
    assert not np.array_equal(tau_c, Loaded(lib, default_model_path()).plan(theta, v), equal_nan=True)


def test_other_hidden_sizes_are_refused_or_built_for(lib, tmp_path):
    model = TorqueModel.random(2, (8, 12))
    path = model.save(tmp_path / "small.npz")
    refused = Loaded(lib, path)
    assert not refused.ok
    assert refused.message.startswith(f"torque model file {path}: ")
    assert "(10, 30)" in refused.message and "(8, 12)" in refused.message and "model_file" in refused.message
    small = _build(tmp_path, "torque_8_12", (8, 12))
    loaded = Loaded(small, path)
    assert loaded.ok, loaded.message
    check_weights(loaded.weights(), weight_vector(model), model.hidden)
    theta, v = random_states(4, 12)
    compiled = CompiledTorqueNetworks(model, 12)
    given = Given(small, model)
    assert np.array_equal(given.plan(theta, v), compiled.evaluate_plan(theta, v), equal_nan=True)
    for t, w in zip(theta, v):
        assert all(np.array_equal(c, p, equal_nan=True) for c, p in zip(given.linearize(t, w),
                                                                         compiled.linearize(t, w)))


def _arrays() -> dict[str, np.ndarray]:
    with np.load(default_model_path()) as npz:
        return {k: npz[k] for k in npz.files}


def _write(path: Path, arrays: dict, *, compressed: bool = False) -> Path:
    with open(path, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return path


def python_message(path: Path) -> str:
    with pytest.raises(TorqueModelFileError) as raised:
        TorqueModel.load(path)
    return str(raised.value)


def _changed(**changes) -> dict:
    arrays = _arrays()
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    return arrays


# (file contents, whether the C message is Python's word for word)
BAD_FILES = {
    "missing_key": (lambda: _changed(w2=None, b3=None), True),
    "format_version": (lambda: _changed(format_version=np.array(2)), True),
    "nan_weight": (lambda: _changed(w2=np.where(np.arange(300).reshape(1, 30, 10) == 7, np.nan, _arrays()["w2"])),
                   True),
    "inf_mean": (lambda: _changed(input_mean=np.full(10, np.inf)), True),
    "shape_b2": (lambda: _changed(b2=np.zeros((6, 29))), True),
    "shape_w1": (lambda: _changed(w1=np.zeros((6, 10, 9))), True),
    "shape_b3": (lambda: _changed(b3=np.zeros((6, 1))), True),
    "std_zero": (lambda: _changed(input_std=np.r_[np.ones(9), 0.0]), False),
    "tau_max": (lambda: _changed(tau_max_mnm=np.array(-1.0)), False),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_model_is_refused_as_python_refuses_it(lib, tmp_path, case):
    make, verbatim = BAD_FILES[case]
    path = _write(tmp_path / f"{case}.npz", make())
    expected = python_message(path)
    loaded = Loaded(lib, path)
    assert not loaded.ok
    print(f"{case}: {loaded.message}")
    if verbatim:
        assert loaded.message == expected
    else:
        assert loaded.message.split(" got ")[0] == expected.split(" got ")[0]


def test_a_file_not_an_uncompressed_npz_is_refused_by_name(lib, tmp_path):
    arrays = _arrays()
    cases = {"absent.npz": None, "text.npz": b"not a zip file\n" * 20,
             "truncated.npz": default_model_path().read_bytes()[:20000],
             "compressed.npz": _write(tmp_path / "c.npz", arrays, compressed=True).read_bytes()}
    flipped = bytearray(default_model_path().read_bytes())
    flipped[13000] ^= 0x40  # inside w1's data: a CRC mismatch
    cases["damaged.npz"] = bytes(flipped)
    for name, content in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        # Python reads a compressed archive, and np.load reads an entry without reaching zipfile's
        # CRC check: the native reader refuses both (no inflate here; a damaged model is refused).
        if name not in ("damaged.npz", "compressed.npz"):
            with pytest.raises(TorqueModelFileError):
                TorqueModel.load(path)
        loaded = Loaded(lib, path)
        assert not loaded.ok
        assert loaded.message.startswith(f"torque model file {path}: expected"), loaded.message
        print(f"{name}: {loaded.message}")
    assert "compression method 8" in Loaded(lib, tmp_path / "compressed.npz").message
    assert "CRC" in Loaded(lib, tmp_path / "damaged.npz").message


def test_big_endian_or_integer_weights_are_refused(lib, tmp_path):
    arrays = _arrays()
    for name, value in (("be", arrays["w3"].astype(">f8")), ("int", np.zeros((6, 30), dtype=np.int64))):
        path = _write(tmp_path / f"{name}.npz", {**arrays, "w3": value})
        loaded = Loaded(lib, path)
        assert not loaded.ok and "w3" in loaded.message, loaded.message


def test_npz_with_metadata_and_zip64_headers_reads(lib, tmp_path):
    # numpy.savez marks every local header zip64; an archive written by zipfile without that reads too.
    src = default_model_path()
    plain = tmp_path / "plain.npz"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(plain, "w", zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    assert Loaded(lib, plain).ok
    meta = json.loads(str(np.load(src)["metadata_json"]))
    assert isinstance(meta, dict)
