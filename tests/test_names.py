"""The alias table: ARKit-52 <-> _L/_R names and the linear weight map between them."""

from __future__ import annotations

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.names import alias_matrix, arkit_names, canonical, from_arkit, map_weights, to_arkit, unmapped

# ICT-FaceKit's 57 expressions (the file stems of ../shared/data/ict-facekit)
ICT = (
    "PupilDilate_L PupilDilate_R browDown_L browDown_R browInnerUp_L browInnerUp_R browOuterUp_L "
    "browOuterUp_R cheekPuff_L cheekPuff_R cheekRaiser_L cheekRaiser_R cheekSquint_L cheekSquint_R "
    "eyeBlink_L eyeBlink_R eyeLookDown_L eyeLookDown_R eyeLookIn_L eyeLookIn_R eyeLookOut_L eyeLookOut_R "
    "eyeLookUp_L eyeLookUp_R eyeSquint_L eyeSquint_R eyeWide_L eyeWide_R jawForward jawLeft jawOpen "
    "jawRight mouthClose mouthDimple_L mouthDimple_R mouthFrown_L mouthFrown_R mouthFunnel mouthLeft "
    "mouthLowerDown_L mouthLowerDown_R mouthPress_L mouthPress_R mouthPucker mouthRight mouthRollLower "
    "mouthRollUpper mouthShrugLower mouthShrugUpper mouthSmile_L mouthSmile_R mouthStretch_L "
    "mouthStretch_R mouthUpperUp_L mouthUpperUp_R noseSneer_L noseSneer_R"
).split()


def test_arkit_names_in_apples_order():
    names = arkit_names()
    assert len(names) == 52 and len(set(names)) == 52
    assert names[:3] == ("eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft")
    assert names[14:18] == ("jawForward", "jawLeft", "jawRight", "jawOpen")
    assert names[-1] == "tongueOut"


@pytest.mark.parametrize("lr, arkit", [
    ("eyeBlink_L", "eyeBlinkLeft"), ("mouthSmile_R", "mouthSmileRight"), ("jawOpen", "jawOpen"),
    ("jawLeft", "jawLeft"), ("mouthRight", "mouthRight"), ("noseSneer_L", "noseSneerLeft"),
])
def test_two_way(lr, arkit):
    assert to_arkit(lr) == arkit
    assert from_arkit(arkit) == lr
    assert to_arkit(arkit) == arkit


def test_spellings_and_case():
    # Live Link Face capitalises; Blender uses .L; some rigs spell _Left
    for n in ("EyeBlinkLeft", "eyeblink_l", "eyeBlink.L", "eyeBlink_Left"):
        assert to_arkit(n) == "eyeBlinkLeft", n
    assert from_arkit("EyeBlinkRight") == "eyeBlink_R"


def test_one_sided_shapes():
    assert to_arkit("browInnerUp_L") == "browInnerUp" == to_arkit("browInnerUp_R")
    assert from_arkit("cheekPuff") == "cheekPuff"
    assert canonical("browInnerUp") == ("browInnerUp_L", "browInnerUp_R")
    # export: mean of the two sides; import: drives both
    w = map_weights(["browInnerUp_L", "browInnerUp_R"], np.array([0.2, 0.6]), ["browInnerUp"])
    np.testing.assert_allclose(w, [0.4])
    w = map_weights(["browInnerUp"], np.array([0.7]), ["browInnerUp_R", "browInnerUp_L"])
    np.testing.assert_allclose(w, [0.7, 0.7])


def test_names_outside_the_table():
    assert to_arkit("cheekRaiser_L") is None
    assert to_arkit("PupilDilate_R") is None
    with pytest.raises(FacebankError, match=r"'eyeBlnkLeft'.*52 ARKit names.*eyeBlinkLeft"):
        from_arkit("eyeBlnkLeft")
    # a name outside the table maps onto the same name only
    np.testing.assert_allclose(alias_matrix(["custom", "jawOpen"], ["jawOpen", "custom"]), [[0, 1], [1, 0]])


def test_ict_to_arkit_and_back():
    m = alias_matrix(ICT, arkit_names())
    assert m.shape == (52, 57)
    assert not m[arkit_names().index("tongueOut")].any()
    assert set(unmapped(ICT, arkit_names())) == {"PupilDilate_L", "PupilDilate_R", "cheekRaiser_L",
                                                 "cheekRaiser_R"}
    rng = np.random.default_rng(0)
    w = rng.random((5, 57))
    a = map_weights(ICT, w, arkit_names())
    assert a.shape == (5, 52)
    np.testing.assert_allclose(a[:, arkit_names().index("eyeBlinkLeft")], w[:, ICT.index("eyeBlink_L")])
    # back to ICT: every shape with a one-to-one ARKit partner survives the round trip
    back = map_weights(arkit_names(), a, ICT)
    for i, n in enumerate(ICT):
        if n.startswith(("browInnerUp", "cheekPuff")):
            pair = [ICT.index(n[:-2] + s) for s in ("_L", "_R")]
            np.testing.assert_allclose(back[:, i], w[:, pair].mean(axis=1))
        elif to_arkit(n) is None:
            assert not back[:, i].any()
        else:
            np.testing.assert_allclose(back[:, i], w[:, i])


def test_identity_and_dtype():
    np.testing.assert_array_equal(alias_matrix(ICT, ICT), np.eye(57))
    w = np.ones((3, 2), np.float32)
    assert map_weights(["a", "b"], w, ["b"]).dtype == np.float32
    with pytest.raises(FacebankError, match=r"weights: last axis must have 2 entries.*\(3, 3\)"):
        map_weights(["a", "b"], np.ones((3, 3)), ["a"])
