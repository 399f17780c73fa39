"""The neutral estimate: known answers on synthetic trajectories (density peak, chosen frame, units, gaps)."""

from __future__ import annotations

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.neutral import carry_neutral, estimate_neutral
from facebank.take import Take


def _take(units="mm", noise=0.2, seed=0) -> tuple[Take, np.ndarray]:
    """Two markers that rest at known positions 70% of the time. Marker 0 starts 6 mm off its rest (the
    performer is mid-gesture at frame 0) and drifts back; both make gestures of 8-12 mm later on."""
    rng = np.random.default_rng(seed)
    T = 600
    rest = np.array([[10.0, 20.0, 30.0], [-5.0, 0.0, 12.0]])
    pos = np.repeat(rest[None], T, axis=0).copy()
    pos[:40, 0] += np.linspace(6.0, 0.0, 40)[:, None] * np.array([0.0, -1.0, 0.0])  # jaw hanging, closes
    for a, b, amp in ((150, 230, 10.0), (330, 400, 12.0), (480, 540, 8.0)):
        bump = np.sin(np.linspace(0, np.pi, b - a)) * amp
        pos[a:b, 0, 1] -= bump
        pos[a:b, 1, 0] += bump * 0.8
    pos += rng.normal(0, noise, pos.shape)
    scale = {"mm": 1.0, "cm": 0.1}[units]
    return Take(names=("jaw", "brow"), positions=pos * scale, rate=60.0, units=units), rest * scale


def test_density_finds_the_rest_position_not_frame_0():
    take, rest = _take()
    assert np.linalg.norm(take.positions[0, 0] - rest[0]) > 5.5
    n = estimate_neutral(take)
    assert n.shape == (2, 3) and n.dtype == np.float64
    # the 3 mm kernel's peak is pulled by the gestures' flanks: within 0.6 mm of the rest, not 6 mm off
    np.testing.assert_allclose(n, rest, atol=0.6)
    assert np.abs(n - rest).max() > 0.3  # the documented bias is real, so the refined variant below matters
    np.testing.assert_allclose(estimate_neutral(take, refine=True), rest, atol=0.1)


def test_frame_method_returns_that_frame():
    take, _ = _take()
    np.testing.assert_array_equal(estimate_neutral(take, method="frame", frame=100),
                                  take.positions[100].astype(np.float64))


def test_bandwidth_is_in_millimetres_whatever_the_take_units():
    mm, rest_mm = _take("mm")
    cm, rest_cm = _take("cm")
    np.testing.assert_allclose(estimate_neutral(cm), estimate_neutral(mm) / 10, atol=1e-5)
    np.testing.assert_allclose(estimate_neutral(cm, bandwidth=0.3, bandwidth_units="cm"),
                               estimate_neutral(cm), atol=1e-9)


def test_a_bandwidth_wider_than_the_gestures_drifts_toward_the_mean():
    take, rest = _take()
    wide = estimate_neutral(take, bandwidth=50.0)
    mean = take.positions.astype(np.float64).mean(axis=0)
    assert np.linalg.norm(wide[0] - mean[0]) < np.linalg.norm(wide[0] - rest[0])  # the peak is lost


def test_a_take_that_begins_in_a_held_pose_still_finds_the_rest():
    """A take that begins inside a pose held for a third of it, 10 mm from the rest (a separate density
    peak: mean shift from frame 0 alone climbs the pose's), finds the rest: the denser of the peak climbed
    from frame 0 and the one climbed from the densest sample. A start given by the caller (a registered rest
    face) is trusted: started inside the pose, the climb stays there."""
    rng = np.random.default_rng(3)
    pos = np.zeros((300, 1, 3))
    pos[:100, 0, 2] = 10.0
    pos += rng.normal(0, 0.2, pos.shape)
    take = Take(names=("m",), positions=pos, rate=60.0, units="mm")
    np.testing.assert_allclose(estimate_neutral(take), [[0, 0, 0.0]], atol=0.1)
    np.testing.assert_allclose(estimate_neutral(take, frame=250), [[0, 0, 0.0]], atol=0.1)
    np.testing.assert_allclose(estimate_neutral(take, start=np.array([[0, 0, 9.5]])), [[0, 0, 10.0]], atol=0.1)


def test_gaps_are_skipped_and_a_missing_start_takes_the_nearest_sample():
    take, rest = _take()
    pos = take.positions.copy()
    pos[:5, 1] = np.nan
    pos[200:260, 0] = np.nan
    gap = take.with_positions(pos)
    np.testing.assert_allclose(estimate_neutral(gap, refine=True), rest, atol=0.1)
    np.testing.assert_array_equal(estimate_neutral(gap, method="frame")[1], pos[5, 1].astype(np.float64))


def test_errors_name_the_problem():
    take, _ = _take()
    with pytest.raises(FacebankError, match="unknown method 'mode'"):
        estimate_neutral(take, method="mode")
    with pytest.raises(FacebankError, match="neutral frame 600 is outside 0..599"):
        estimate_neutral(take, frame=600)
    with pytest.raises(FacebankError, match="bandwidth must be a finite length > 0"):
        estimate_neutral(take, bandwidth=0.0)
    px = Take(names=("a",), positions=np.zeros((3, 1, 2)), rate=30.0, units="px")
    with pytest.raises(FacebankError, match="bandwidth_units='px'"):
        estimate_neutral(px)
    np.testing.assert_array_equal(estimate_neutral(px, bandwidth=2.0, bandwidth_units="px"), np.zeros((1, 2)))
    pos = take.positions.copy()
    pos[:, 1] = np.nan
    with pytest.raises(FacebankError, match="marker brow has no valid sample"):
        estimate_neutral(take.with_positions(pos))


def test_carry_neutral_maps_a_rest_take_into_another_head_frame():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    rest = rng.uniform(-50, 50, (6, 3))
    names = [f"m{i}" for i in range(6)]
    R = Rotation.from_euler("xyz", [3, -5, 8], degrees=True).as_matrix()
    other = rest @ R.T + [4.0, -2.0, 7.0]  # the same face in the other take's head frame
    pos = np.repeat(other[None], 50, axis=0)
    pos[10:30, 4:] += [0.0, -6.0, 0.0]  # expressions on the non-stable markers
    take = Take(names=tuple(names), positions=pos, rate=60.0, units="mm")
    np.testing.assert_allclose(carry_neutral(rest, names, take, names[:4]), other, atol=1e-4)
    with pytest.raises(FacebankError, match="need 3 stable markers in both takes"):
        carry_neutral(rest, names, take, ["m0", "zz"])
