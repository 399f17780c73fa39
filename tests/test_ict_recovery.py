"""The real ICT-FaceKit bank: synthetic weights -> noisy markers at 68 landmarks + eyelid and lip
vertices -> weights recovered on the identifiable shapes; full-head vertex RMSE reported."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import Binding
from facebank.solve import Solver

NOISE_CM = 0.002  # 0.02 mm, per axis
FACE = 9409  # ICT face region: vertices 0..9408 (NOTICE.md)


def ict_marker_vertices(bank, landmarks):
    """68 landmarks plus, per shape family, the face vertices it moves most (eyelids, lips, cheeks, eyes)."""
    extra = []
    for name in ["eyeBlink_L", "eyeBlink_R", "eyeWide_L", "eyeWide_R", "mouthPucker", "mouthFunnel",
                 "mouthRollLower", "mouthRollUpper", "mouthShrugUpper", "mouthShrugLower", "mouthClose",
                 "cheekPuff_L", "cheekPuff_R", "noseSneer_L", "noseSneer_R", "mouthPress_L", "mouthPress_R"]:
        d = np.linalg.norm(bank.deltas[bank.index(name)][:FACE], axis=1)
        extra += np.argsort(d)[-2:].tolist()
    return list(dict.fromkeys(int(v) for v in landmarks["idx_to_landmark_verts"] + extra))


def test_ict_recovery(ict_bank, ict_landmarks):
    bank = ict_bank
    verts = ict_marker_vertices(bank, ict_landmarks)
    binding = Binding.from_vertices(verts)
    A = binding.design(bank)
    # a shape is identifiable at this noise when its predicted standard error (unconstrained) is 4x
    # below the 0.02 tolerance
    seen = np.linalg.norm(A, axis=0) > 1e-6  # PupilDilate and eyeLook* move only the eyeballs
    sd = np.full(bank.n_expressions, np.inf)
    sd[seen] = NOISE_CM * np.sqrt(np.diag(np.linalg.inv(A[:, seen].T @ A[:, seen])))
    ident = np.nonzero(sd <= 0.005)[0]
    assert len(ident) >= 25, f"only {len(ident)} identifiable shapes"
    rng = np.random.default_rng(7)
    T = 40
    W = np.where(rng.random((T, bank.n_expressions)) < 0.3, rng.random((T, bank.n_expressions)), 0.0)
    clean = np.einsum("tn,mn->tm", W, A)
    E = clean + rng.normal(scale=NOISE_CM, size=clean.shape)
    with pytest.warns(UserWarning, match="PupilDilate_L"):
        solver = Solver.from_binding(bank, binding)
    res = solver.solve_take(E)
    assert (res.status == 0).all()
    err = np.abs(res.weights - W)
    worst = err[:, ident].max()
    from facebank.rebuild import rebuild

    head_rmse_mm = float(np.sqrt(np.mean(np.sum((rebuild(bank, res.weights) - rebuild(bank, W)) ** 2, axis=2)))) * 10
    print(f"\nICT recovery: {len(verts)} markers, {len(ident)}/{bank.n_expressions} identifiable shapes, "
          f"max weight error {worst:.4f} (all shapes: {err.max():.3f}), full-head vertex RMSE {head_rmse_mm:.4f} mm")
    assert worst <= 0.02
    assert head_rmse_mm < 0.5  # the unseen eyeball shapes (eyeLook*, PupilDilate) dominate it
