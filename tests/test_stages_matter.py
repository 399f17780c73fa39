"""Every factor of the solve changes the answer: calibration ratios, gains, the motion pitch, the
registration's linear map, marker and axis weights (issue 24).

The data are noisy (no weights reproduce the markers exactly), so each factor moves the optimum; the
expected weights are an oracle written here from the objective's definition and solved by scipy's
``lsq_linear`` (the bank's deltas read at the bound vertices, the displacements from the take's own
positions): neither the design nor the displacements come from the code under test. The pipeline (offline
and live) must match it to 1e-6, and the oracle without any one factor must be far from it, so a stage
that stops applying its factor fails here, without ``../shared``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from facebank.bank import Bank
from facebank.binding import MarkerEntry, MarkerMap
from facebank.pipeline import FramePipeline
from facebank.take import Take

K, N, T = 10, 4, 40
PITCH_DEG = 14.0
#: the registration's take -> model map: a scale and a turn (a performer larger than the character)
LINEAR = 0.85 * np.array([[0.96, -0.28, 0.0], [0.28, 0.96, 0.0], [0.0, 0.0, 1.0]])


def _pitch(deg: float) -> np.ndarray:
    """The rotation about x by ``deg`` degrees, y toward z (as ``[registration] motion_pitch_deg``)."""
    a = np.deg2rad(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])


def _scene(seed: int = 0):
    """A 4-shape bank over K moving vertices (2 still ones), a map with a weight, a per-axis gain and a
    ratio per marker, axis weights and a motion pitch, and a noisy performer (frame 0 at rest)."""
    rng = np.random.default_rng(seed)
    v = K + 2
    neutral = rng.uniform(-5, 5, (v, 3))
    deltas = np.zeros((N, v, 3))
    deltas[:, :K] = rng.normal(0, 0.6, (N, K, 3))
    bank = Bank(names=tuple(f"s{i}" for i in range(N)), neutral=neutral, deltas=deltas, face_sizes=[3],
                face_vertices=[0, 1, 2])
    weights = rng.uniform(0.3, 3.0, K)
    gains = rng.uniform(0.5, 1.6, (K, 3))
    ratios = rng.uniform(0.6, 1.7, K)
    axis = (1.0, 0.7, 0.35)
    names = tuple(f"m{k}" for k in range(K))
    mmap = MarkerMap(
        markers=tuple(MarkerEntry(name=n, vertex=k, weight=float(weights[k]), gain=tuple(map(float, gains[k])))
                      for k, n in enumerate(names)),
        units="cm", axis_weights=axis,
        extra={"calibration": {"ratios": {n: float(r) for n, r in zip(names, ratios)}},
               "registration": {"linear": LINEAR.tolist(), "motion_pitch_deg": PITCH_DEG}})
    # the performer: a face the model explains roughly, plus noise the size of a third of the motion
    w_true = np.clip(rng.normal(0.45, 0.4, (T, N)), 0, 1)
    w_true[0] = 0.0
    motion = np.einsum("tn,nkd->tkd", w_true, deltas[:, :K]) * ratios[None, :, None]
    motion = (motion / gains[None]) @ _pitch(PITCH_DEG)  # the pitch's inverse, row vectors
    motion = motion @ np.linalg.inv(LINEAR).T  # and the registration's
    motion += rng.normal(0, 0.25, motion.shape)
    motion[0] = 0.0
    pos = neutral[None, :K] + motion
    take = Take(names=names, positions=pos, rate=60.0, units="cm", source="stages.trc")
    parts = dict(deltas=deltas[:, :K], weights=weights, gains=gains, ratios=ratios, axis=np.asarray(axis),
                 pitch=PITCH_DEG, linear=LINEAR)
    return bank, mmap, take, parts


def _oracle(pos: np.ndarray, parts: dict, *, dims: int = 3, **drop) -> np.ndarray:
    """minimize ||W (A w - e_t)||^2, 0 <= w <= 1, per frame: A[k*D + d, n] = ratio_k deltas[n, k, d],
    e_t[k*D + d] = gain_kd (P L (x_tk - x_0k))_d with L the registration's map and P the pitch rotation,
    W = weight_k axis_d. ``drop``: leave a factor out (ratios, gains, pitch, linear, weights, axis = True)."""
    p = {k: v for k, v in parts.items()}
    if drop.get("ratios"):
        p["ratios"] = np.ones(K)
    if drop.get("gains"):
        p["gains"] = np.ones((K, 3))
    if drop.get("pitch") or dims == 2:
        p["pitch"] = 0.0
    if drop.get("weights"):
        p["weights"] = np.ones(K)
    if drop.get("axis"):
        p["axis"] = np.ones(3)
    if drop.get("linear"):
        p["linear"] = np.eye(3)
    a = np.zeros((K * dims, N))
    for k in range(K):
        for d in range(dims):
            a[k * dims + d] = p["ratios"][k] * p["deltas"][:, k, d]
    rw = np.array([p["weights"][k] * p["axis"][d] for k in range(K) for d in range(dims)])
    rot = _pitch(p["pitch"])[:dims, :dims] @ p["linear"][:dims, :dims]
    out = np.zeros((len(pos), N))
    for t in range(len(pos)):
        e = np.zeros(K * dims)
        for k in range(K):
            moved = rot @ (pos[t, k] - pos[0, k])
            for d in range(dims):
                e[k * dims + d] = p["gains"][k, d] * moved[d]
        out[t] = lsq_linear(rw[:, None] * a, rw * e, bounds=(0.0, 1.0), method="bvls", tol=1e-13).x
    return out


@pytest.fixture(scope="module")
def scene():
    return _scene()


@pytest.mark.parametrize("method", ["normal", "lsq"])
def test_the_offline_solve_applies_ratios_gains_pitch_and_weights(scene, method):
    bank, mmap, take, parts = scene
    want = _oracle(take.positions.astype(np.float64), parts)
    pipe = FramePipeline.from_map(bank, mmap)
    got = pipe.take(take, pipe.options.override(method=method)).weights
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_the_live_stream_applies_ratios_gains_pitch_and_weights(scene):
    bank, mmap, take, parts = scene
    pos = take.positions.astype(np.float64)
    want = _oracle(pos, parts)
    stream = FramePipeline.from_map(bank, mmap).stream(neutral=pos[0])
    got = np.array([stream.step(pos[t], t / 60.0).weights for t in range(T)])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_a_2d_solve_applies_ratios_gains_and_weights(scene):
    bank, mmap, take, parts = scene
    flat = Take(names=take.names, positions=take.positions[:, :, :2].copy(), rate=take.rate, units="cm",
                source="flat.csv")
    want = _oracle(flat.positions.astype(np.float64), parts, dims=2)
    got = FramePipeline.from_map(bank, mmap, dims=2).take(flat).weights
    np.testing.assert_allclose(got, want, atol=1e-6)
    for factor in ("ratios", "gains", "linear", "weights", "axis"):
        assert np.abs(_oracle(flat.positions.astype(np.float64), parts, dims=2, **{factor: True}) - want).max() > 0.02


@pytest.mark.parametrize("factor", ["ratios", "gains", "pitch", "linear", "weights", "axis"])
def test_each_factor_moves_the_optimum(scene, factor):
    """The check above can fail: leaving out any one factor moves the solved weights well beyond 1e-6."""
    _, _, take, parts = scene
    pos = take.positions.astype(np.float64)
    full = _oracle(pos, parts)
    without = _oracle(pos, parts, **{factor: True})
    assert np.abs(without - full).max() > 0.02, factor
    # the data are not exactly fittable: the residual at the optimum is far from 0
    a = parts["ratios"][:, None, None] * np.moveaxis(parts["deltas"], 0, -1)  # (K, 3, N)
    e = (pos[1:] - pos[0]) @ (_pitch(PITCH_DEG) @ LINEAR).T * parts["gains"][None]
    fit = np.einsum("kdn,tn->tkd", a, full[1:])
    assert np.sqrt(np.mean((fit - e) ** 2)) > 0.1


def test_the_map_read_from_toml_keeps_every_factor(scene, tmp_path):
    """Written and read back, the map still solves to the oracle (no factor lost on the way to disk)."""
    from facebank.formats.maptoml import read_map, write_map

    bank, mmap, take, parts = scene
    back = read_map(write_map(tmp_path / "map.toml", mmap))
    want = _oracle(take.positions.astype(np.float64), parts)
    np.testing.assert_allclose(FramePipeline.from_map(bank, back).take(take).weights, want, atol=1e-6)
