"""Independent oracles (issue 24): the per-frame lsq path and the whole-take solve against systems written
out here from their objectives and solved by scipy's ``lsq_linear``, and a Live Link Face packet built
byte by byte from the protocol's layout and read by the library's reader.

Nothing here builds its reference with the code it checks: the stacked systems are dense matrices
assembled row by row in this file (no ``stacked_system``, ``rigid_columns`` or ``temporal_objective``),
and the packet is packed field by field (no ``encode_livelink``)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from facebank.solve import Solver
from facebank.temporal import temporal_solve


def _rigid(points: np.ndarray) -> np.ndarray:
    """(3K, 6): the small rotations about x, y, z through the points' centroid (a x (p - c)), then the
    unit translations, marker-major rows."""
    c = points.mean(axis=0)
    cols = []
    for a in np.eye(3):
        cols.append(np.cross(a, points - c).ravel())
    for a in np.eye(3):
        cols.append(np.tile(a, len(points)))
    return np.stack(cols, axis=1)


def _problem(seed: int, k: int = 8, n: int = 10, t: int = 30):
    """A bank-like design (3K, N), noisy displacements (T, 3K) with a gap, row weights, bound points."""
    rng = np.random.default_rng(seed)
    a = rng.normal(0, 1, (3 * k, n)) * (rng.random((3 * k, n)) < 0.7)
    truth = np.clip(rng.normal(0.4, 0.45, (t, n)), 0, 1)
    pts = rng.uniform(-4, 4, (k, 3))
    head = rng.normal(0, 0.02, (t, 6))
    e = truth @ a.T + head @ _rigid(pts).T + rng.normal(0, 0.3, (t, 3 * k))
    e[4, 3:9] = np.nan   # markers 1 and 2 lost for a frame
    e[11:14, 0:3] = np.nan
    rw = np.repeat(rng.uniform(0.4, 2.5, k), 3)
    return a, e, rw, pts


# ---------------------------------------------------------------------------------------------------
# the per-frame solve on its lsq path

def _lsq_frame(a, e, rw, lo, hi, *, mu=0.0, w_prev=None, beta=0.0, pts=None):
    """minimize ||W (A w + R nu - e)||^2 + mu^2 ||w - w_prev||^2 + beta sum w,  lo <= w <= hi (lo >= 0),
    nu free: one dense system [W A, W R; mu I, 0] x = [W e; mu w_prev]; the linear term folded into the
    right-hand side (d' = d - C (C^T C)^-1 c / 2), which leaves the minimiser unchanged."""
    n = a.shape[1]
    ok = np.isfinite(e)
    blocks = [rw[ok, None] * a[ok]]
    if pts is not None:
        blocks.append(rw[ok, None] * _rigid(pts)[ok])
    top = np.hstack(blocks)
    nr = top.shape[1] - n
    rows, rhs = [top], [rw[ok] * e[ok]]
    if mu:
        rows.append(np.hstack([mu * np.eye(n), np.zeros((n, nr))]))
        rhs.append(mu * w_prev)
    c_mat, d = np.vstack(rows), np.concatenate(rhs)
    c = np.r_[np.full(n, beta), np.zeros(nr)]
    if beta:
        d = d - c_mat @ np.linalg.solve(c_mat.T @ c_mat, c / 2)
    x = lsq_linear(c_mat, d, bounds=(np.r_[lo, np.full(nr, -np.inf)], np.r_[hi, np.full(nr, np.inf)]),
                   method="bvls", tol=1e-14, max_iter=10000).x
    return x[:n], x[n:]


@pytest.mark.parametrize("mu, beta, rigid", [(0.0, 0.0, False), (0.8, 0.0, False), (0.5, 0.3, False),
                                             (0.6, 0.0, True), (0.7, 0.4, True)])
def test_lsq_path_against_the_stacked_system(mu, beta, rigid):
    a, e, rw, pts = _problem(0)
    n = a.shape[1]
    lo, hi = np.zeros(n), np.linspace(0.6, 1.4, n)
    s = Solver(a, row_weights=rw, lo=lo, hi=hi, method="lsq", smoothness=mu, l1=beta, rigid=rigid,
               points=pts if rigid else None)
    assert s.path == "lsq"
    take = s.solve_take(e)
    w_prev = np.zeros(n)  # a take starts from rest
    for t in range(len(e)):
        want, nu = _lsq_frame(a, e[t], rw, lo, hi, mu=mu, w_prev=w_prev, beta=beta, pts=pts if rigid else None)
        np.testing.assert_allclose(take.weights[t], want, atol=1e-6, err_msg=f"frame {t}")
        if rigid:
            np.testing.assert_allclose(take.rigid[t], nu, atol=1e-6, err_msg=f"frame {t}")
        # the reported objective is the objective written out, at the solver's weights
        x = take.weights[t]
        ok = np.isfinite(e[t])
        fit = a @ x + (_rigid(pts) @ take.rigid[t] if rigid else 0.0)
        f = (float(np.sum((rw * (fit - e[t]))[ok] ** 2)) + mu ** 2 * float(np.sum((x - w_prev) ** 2))
             + beta * float(np.abs(x).sum()))
        assert take.objective[t] == pytest.approx(f, rel=1e-9, abs=1e-12)
        w_prev = want


@pytest.mark.parametrize("method", ["lsq", "normal"])
def test_lsq_path_general_bounds_and_a_weight_below_zero(method):
    """Bounds on both sides of 0 (no L1: the box is the whole constraint), an underdetermined frame
    (more shapes than rows) made unique by the smoothness term; the normal path reaches the same optimum."""
    a, e, rw, _ = _problem(1, k=4, n=16)
    n = a.shape[1]
    lo = np.r_[-0.5, -1.0, np.zeros(n - 2)]
    hi = np.r_[0.5, 1.0, np.full(n - 2, 1.2)]
    s = Solver(a, row_weights=rw, lo=lo, hi=hi, smoothness=0.9, method=method)
    assert s.path == method
    take = s.solve_take(e)
    w_prev = np.zeros(n)
    for t in range(len(e)):
        want, _ = _lsq_frame(a, e[t], rw, lo, hi, mu=0.9, w_prev=w_prev)
        np.testing.assert_allclose(take.weights[t], want, atol=1e-6, err_msg=f"frame {t}")
        w_prev = want
    assert (take.weights[:, :2] < -1e-3).any()  # the negative side is used


# ---------------------------------------------------------------------------------------------------
# the whole-take solve

def _temporal_oracle(a, e, rw, lo, hi, first, second, *, beta=0.0, pts=None):
    """minimize sum_t ||W_t (A w_t + R nu_t - e_t)||^2 + mu1^2 sum ||w_t - w_{t-1}||^2
    + mu2^2 sum ||w_{t+1} - 2 w_t + w_{t-1}||^2 + beta sum w: one dense system over x = (w_0, nu_0, w_1, ...),
    rows written frame by frame and difference by difference."""
    t_n, m = e.shape
    n = a.shape[1]
    r = _rigid(pts) if pts is not None else np.zeros((m, 0))
    nr = r.shape[1]
    size = n + nr
    rows, rhs = [], []
    for t in range(t_n):
        for i in range(m):
            if np.isfinite(e[t, i]):
                row = np.zeros(t_n * size)
                row[t * size:t * size + n] = rw[i] * a[i]
                row[t * size + n:(t + 1) * size] = rw[i] * r[i]
                rows.append(row)
                rhs.append(rw[i] * e[t, i])
    for t in range(1, t_n):
        for j in range(n):
            row = np.zeros(t_n * size)
            row[t * size + j], row[(t - 1) * size + j] = first, -first
            rows.append(row)
            rhs.append(0.0)
    for t in range(1, t_n - 1):
        for j in range(n):
            row = np.zeros(t_n * size)
            row[(t - 1) * size + j], row[t * size + j], row[(t + 1) * size + j] = second, -2 * second, second
            rows.append(row)
            rhs.append(0.0)
    c_mat, d = np.array(rows), np.array(rhs)
    c = np.tile(np.r_[np.full(n, beta), np.zeros(nr)], t_n)
    if beta:
        d = d - c_mat @ np.linalg.solve(c_mat.T @ c_mat, c / 2)
    blo = np.tile(np.r_[lo, np.full(nr, -np.inf)], t_n)
    bhi = np.tile(np.r_[hi, np.full(nr, np.inf)], t_n)
    x = lsq_linear(c_mat, d, bounds=(blo, bhi), method="bvls", tol=1e-14, max_iter=20000).x.reshape(t_n, size)
    return x[:, :n], x[:, n:]


@pytest.mark.parametrize("first, second, beta, rigid", [(1.0, 0.0, 0.0, False), (0.0, 1.5, 0.0, False),
                                                        (0.6, 1.2, 0.0, False), (0.8, 0.5, 0.3, False),
                                                        (0.5, 1.0, 0.0, True), (0.7, 0.7, 0.4, True)])
def test_temporal_solve_against_the_stacked_system(first, second, beta, rigid):
    a, e, rw, pts = _problem(2, k=6, n=6, t=16)
    n = a.shape[1]
    lo, hi = np.zeros(n), np.full(n, 0.9)
    res = temporal_solve(a, e, row_weights=rw, lo=lo, hi=hi, first=first, second=second, l1=beta,
                         rigid_points=pts if rigid else None)
    assert res.success, res.message
    want, nu = _temporal_oracle(a, e, rw, lo, hi, first, second, beta=beta, pts=pts if rigid else None)
    np.testing.assert_allclose(res.weights, want, atol=1e-6)
    if rigid:
        np.testing.assert_allclose(res.rigid, nu, atol=1e-6)
    # the objective it reports, written out at its own weights
    w = res.weights
    fit = w @ a.T + (res.rigid @ _rigid(pts).T if rigid else 0.0)
    ok = np.isfinite(e)
    f = float(np.sum(((fit - np.where(ok, e, 0.0)) * rw)[ok] ** 2))
    f += first ** 2 * sum(float(np.sum((w[t] - w[t - 1]) ** 2)) for t in range(1, len(w)))
    f += second ** 2 * sum(float(np.sum((w[t + 1] - 2 * w[t] + w[t - 1]) ** 2)) for t in range(1, len(w) - 1))
    f += beta * float(np.abs(w).sum())
    assert res.objective == pytest.approx(f, rel=1e-9)
    # and the smoothing mattered: the per-frame optimum is elsewhere
    alone, _ = _temporal_oracle(a, e, rw, lo, hi, 0.0, 0.0, beta=beta, pts=pts if rigid else None)
    assert np.abs(alone - want).max() > 0.02


def test_the_pipelines_temporal_solve_against_the_stacked_system():
    """A whole take through ``FramePipeline`` with ``temporal``: the same oracle on the design and the
    displacements written out from the bank, the map's ratios, gains, registration, pitch and weights."""
    from test_stages_matter import LINEAR, K, N, PITCH_DEG, _pitch, _scene

    from facebank.pipeline import FramePipeline

    bank, mmap, take, parts = _scene(3)
    pipe = FramePipeline.from_map(bank, mmap)
    got = pipe.take(take, pipe.options.override(temporal=(0.8, 1.5))).weights
    pos = take.positions.astype(np.float64)
    a = np.zeros((3 * K, N))
    e = np.zeros((len(pos), 3 * K))
    for k in range(K):
        for d in range(3):
            a[3 * k + d] = parts["ratios"][k] * parts["deltas"][:, k, d]
        e[:, 3 * k:3 * k + 3] = (pos[:, k] - pos[0, k]) @ (_pitch(PITCH_DEG) @ LINEAR).T * parts["gains"][k]
    rw = np.array([parts["weights"][k] * parts["axis"][d] for k in range(K) for d in range(3)])
    want, _ = _temporal_oracle(a, e, rw, bank.lo, bank.hi, 0.8, 1.5)
    np.testing.assert_allclose(got, want, atol=1e-6)


# ---------------------------------------------------------------------------------------------------
# Live Link Face: a packet from the protocol's layout

#: Unreal's EARFaceBlendShape order, the order Live Link Face sends its 61 values in
UNREAL_ORDER = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawLeft", "JawRight", "JawOpen", "MouthClose",
    "MouthFunnel", "MouthPucker", "MouthLeft", "MouthRight", "MouthSmileLeft", "MouthSmileRight",
    "MouthFrownLeft", "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft",
    "MouthStretchRight", "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper",
    "MouthPressLeft", "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight",
    "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw",
    "RightEyePitch", "RightEyeRoll",
)


def _packet(frame: int, subframe: float, numerator: int, denominator: int, values: dict) -> bytes:
    """Live Link Face's UDP packet, big-endian: uint8 packet version (6); int32 byte length + the device
    id (UTF-8); int32 byte length + the subject name; FQualifiedFrameTime = int32 frame number, float32
    sub-frame, int32 rate numerator, int32 rate denominator; uint8 value count (61); 61 float32 in
    EARFaceBlendShape order (52 shapes, head yaw/pitch/roll, left and right eye yaw/pitch/roll, radians)."""
    device = "6F1B2C4D-0A1B-4C2D-8E3F-A1B2C3D4E5F6".encode("utf-8")
    subject = "iPhoneFace".encode("utf-8")
    out = bytes([6])
    out += len(device).to_bytes(4, "big", signed=True) + device
    out += len(subject).to_bytes(4, "big", signed=True) + subject
    out += frame.to_bytes(4, "big", signed=True)
    out += struct.pack(">f", subframe)
    out += numerator.to_bytes(4, "big", signed=True) + denominator.to_bytes(4, "big", signed=True)
    out += bytes([len(UNREAL_ORDER)])
    for name in UNREAL_ORDER:
        out += struct.pack(">f", values.get(name, 0.0))
    assert len(out) == 1 + 4 + len(device) + 4 + len(subject) + 16 + 1 + 61 * 4
    return out


def _arkit(name: str) -> str:
    """Unreal's spelling -> ARKit's (EyeBlinkLeft -> eyeBlinkLeft)."""
    return name[0].lower() + name[1:]


def _rotation(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def test_a_live_link_face_packet_built_from_the_protocol_is_read_by_name_and_time():
    from facebank.live.protocol import LiveLinkDecoder
    from facebank.names import arkit_names

    values = {name: (i + 1) / 64.0 for i, name in enumerate(UNREAL_ORDER[:52])}  # every shape its own value
    values.update(HeadYaw=0.0, HeadPitch=0.0, HeadRoll=0.0)
    dec = LiveLinkDecoder()
    (fr,) = dec.decode(_packet(1234, 0.5, 30000, 1001, values), now=0.0)
    assert fr.frame == 1234
    assert fr.time == pytest.approx((1234 + 0.5) * 1001 / 30000, rel=1e-12)
    names = arkit_names()
    assert len(fr.weights) == 52
    for name in UNREAL_ORDER[:52]:
        assert fr.weights[names.index(_arkit(name))] == pytest.approx(values[name], abs=1e-7), name
    np.testing.assert_allclose(fr.head[:3, :3], np.eye(3), atol=1e-7)
    # the next frame, a quarter frame in
    (fr2,) = dec.decode(_packet(1235, 0.25, 30000, 1001, {"JawOpen": 0.75}), now=0.1)
    assert fr2.time == pytest.approx(1235.25 * 1001 / 30000, rel=1e-12)
    assert fr2.weights[names.index("jawOpen")] == pytest.approx(0.75) and fr2.weights.sum() == pytest.approx(0.75)
    # cut by one byte, or a count that disagrees with the bytes: malformed, never read
    for bad in (_packet(1236, 0.0, 30000, 1001, values)[:-1], _packet(1237, 0.0, 30000, 1001, values) + b"\0\0\0\0"):
        assert dec.decode(bad, now=0.2) == []
    assert dec.drops["malformed"] == 2
    # another sender at 60 fps
    (fr3,) = LiveLinkDecoder().decode(_packet(1300, 0.25, 60, 1, {"JawOpen": 0.5}), now=0.0)
    assert fr3.time == pytest.approx(1300.25 / 60, rel=1e-12)


@pytest.mark.parametrize("name, axis", [("HeadYaw", "y"), ("HeadPitch", "x"), ("HeadRoll", "z")])
def test_live_link_head_angles_turn_about_their_own_axes(name, axis):
    """Yaw about the up axis (y), pitch about the left-right axis (x), roll about the view axis (z), and
    the three together as R = Ry(yaw) Rx(pitch) Rz(roll) (the reader's documented order)."""
    from facebank.live.protocol import LiveLinkDecoder

    (fr,) = LiveLinkDecoder().decode(_packet(10, 0.0, 60, 1, {name: 0.4}), now=0.0)
    np.testing.assert_allclose(fr.head[:3, :3], _rotation(axis, 0.4), atol=1e-6)
    (both,) = LiveLinkDecoder().decode(_packet(11, 0.0, 60, 1, {"HeadYaw": 0.3, "HeadPitch": -0.2,
                                                                "HeadRoll": 0.1}), now=0.0)
    want = _rotation("y", 0.3) @ _rotation("x", -0.2) @ _rotation("z", 0.1)
    np.testing.assert_allclose(both.head[:3, :3], want, atol=1e-6)
