"""Scale calibration: known gains on a synthetic range of motion, still markers, overrides, real data."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facebank.bank import Bank
from facebank.binding import MarkerEntry, MarkerMap
from facebank.calibrate import calibrate, calibration_table
from facebank.errors import FacebankError
from facebank.take import Take


def _bank() -> Bank:
    """8 vertices; expression 0 moves vertex 4 by (2, 0, 0) cm, expression 1 moves it by (0, -1, 0.5)
    and vertex 5 by (0, 3, 0); vertices 0..3 (the skull) never move."""
    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [5, 5, 5], [6, 5, 5], [7, 5, 5],
                      [8, 5, 5]], float)
    deltas = np.zeros((2, 8, 3))
    deltas[0, 4] = [2.0, 0, 0]
    deltas[1, 4] = [0, -1.0, 0.5]
    deltas[1, 5] = [0, 3.0, 0]
    return Bank(names=("a", "b"), neutral=verts, deltas=deltas, face_sizes=[3, 3],
                face_vertices=[0, 1, 2, 4, 5, 6])


def _map(stable=True) -> MarkerMap:
    entries = tuple(MarkerEntry(name=f"m{v}", vertex=v) for v in range(7))
    extra = {"stabilise": {"markers": ["m0", "m1", "m2", "m3"]}} if stable else {}
    return MarkerMap(markers=entries, units="cm", extra=extra)


def _rom(head_motion=True) -> Take:
    """The performer (in mm) moves m4 up to 40 mm in x and 10 mm in y, m5 up to 15 mm in y; m6 stays."""
    t = 200
    base = _bank().neutral.astype(np.float64)[:7] * 10.0  # mm
    pos = np.repeat(base[None], t, axis=0)
    s = np.sin(np.linspace(0, 6 * np.pi, t))
    pos[:, 4, 0] += 40.0 * s
    pos[:, 4, 1] += 10.0 * np.abs(s)
    pos[:, 5, 1] -= 15.0 * np.clip(s, 0, 1)
    if head_motion:
        R = Rotation.from_euler("xyz", np.stack([s * 3, s * 2, s], 1), degrees=True).as_matrix()
        pos = np.einsum("bij,bkj->bki", R, pos) + np.stack([s * 8, s * 4, -s * 2], 1)[:, None]
    return Take(names=tuple(f"m{v}" for v in range(7)), positions=pos, rate=60.0, units="mm")


def test_gains_on_a_synthetic_range_of_motion():
    with pytest.warns(UserWarning, match=r"markers \['m6'\] never move"):
        out = calibrate(_bank(), _map(), _rom())
    g = {e.name: e.gain for e in out.markers}
    # m4: model x 2 cm / marker 4 cm; y 1 cm / 1 cm; z 0.5 cm / no motion -> 1
    np.testing.assert_allclose(g["m4"], [0.5, 1.0, 1.0], rtol=1e-3)
    # m5: model y 3 cm / marker 1.5 cm
    np.testing.assert_allclose(g["m5"], [1.0, 2.0, 1.0], rtol=1e-3)
    assert g["m6"] == (1.0, 1.0, 1.0)
    for n in ("m0", "m1", "m2", "m3"):  # the skull: still, gain 1, no warning for stable markers
        assert g[n] == (1.0, 1.0, 1.0)
    assert out.extra["stabilise"] == _map().extra["stabilise"]
    assert [e.vertex for e in out.markers] == list(range(7))


def test_without_stabilisation_head_motion_spoils_the_gains():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ok = calibrate(_bank(), _map(stable=False), _rom(head_motion=False))
        bad = calibrate(_bank(), _map(stable=False), _rom(head_motion=True))
    assert ok.markers[4].gain[0] == pytest.approx(0.5, rel=1e-3)
    assert abs(bad.markers[4].gain[0] - 0.5) > 0.01


def test_overrides_and_limits():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = calibrate(_bank(), _map(), _rom(), overrides={"m4": 0.5, "m5": [1.0, 2.0, 1.0]},
                        limits=(0.1, 1.5))
    np.testing.assert_allclose(out.markers[4].gain, [0.25, 0.5, 0.5], rtol=1e-3)  # one factor, all axes
    np.testing.assert_allclose(out.markers[5].gain, [1.0, 3.0, 1.0], rtol=1e-3)  # clipped to 1.5, then x2
    assert out.extra["calibration"]["overridden"] == ["m4", "m5"]
    with pytest.raises(FacebankError, match=r"overrides name markers \['zz'\]"):
        calibrate(_bank(), _map(), _rom(), overrides={"zz": 2.0})


def test_table_and_several_takes():
    rom = _rom()
    half = rom.with_positions(rom.positions * np.float32(1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = calibrate(_bank(), _map(), [rom.frames(0, 40), half])
    np.testing.assert_allclose(out.markers[4].gain[0], 0.5, rtol=1e-3)
    tab = calibration_table(_bank(), out, rom)
    assert tab["model"].shape == (7, 3)
    np.testing.assert_allclose(tab["model"][4], [2.0, 1.0, 0.5])


def test_gain_map_roundtrips_through_toml(tmp_path):
    from facebank.formats.maptoml import read_map, write_map

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = calibrate(_bank(), _map(), _rom())
    back = read_map(write_map(tmp_path / "cal.toml", out))
    assert [e.gain for e in back.markers] == [e.gain for e in out.markers]


def test_missing_reference_marker_is_reported():
    rom = _rom()
    pos = rom.positions.copy()
    pos[0, 5] = np.nan
    with pytest.raises(FacebankError, match=r"markers \['m5'\] are missing in the reference frame 0"):
        calibrate(_bank(), _map(), rom.with_positions(pos))
