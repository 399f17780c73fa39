"""Make examples/animface-ict.toml: the 41 AnimFace markers bound to the ICT-FaceKit head.

How it was made (rerun it to reproduce the map):
1. Orientation. Both the ICT neutral and the AnimFace takes are Y up, +Z forward (the nose tip has the
   largest Z) and +X on the subject's left (ICT landmark 45, the left eye's outer corner, is at
   x = +4.46 cm; the performer's L markers are at larger X), so markers pair with vertices without a
   mirror.
2. Registration (facebank.register) from frame 0 of CheeksMoCap, a near-neutral face: 15 markers on
   well-defined features are paired with ICT landmark vertices (68-point Multi-PIE order from
   vertex_indices.json) plus a chin-front vertex; a similarity (Umeyama) carries the marker cloud onto
   the mesh, a thin-plate warp through the pairs absorbs the performer's other proportions, and every
   marker is projected onto the closest point of the face region (vertices 0..9408).
3. Stable markers: the forehead row and the nose bridge.
4. Calibration (facebank.calibrate) on both AnimFace takes pooled as the range of motion, stabilised,
   gains bounded to [0.5, 2] (the takes are not a full range of motion).
5. Check: per marker, the distance to the surface and the expressions that move its bound point most
   are printed; they should name the region's shapes (mouth corners -> smile/stretch, eyelids -> blink).

    python examples/make_animface_map.py [--shared ../shared/data] [-o examples/animface-ict.toml]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
try:
    import facebank  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from facebank import load_bank  # noqa: E402
from facebank.calibrate import calibrate, calibration_table  # noqa: E402
from facebank.formats.c3d import read_c3d  # noqa: E402
from facebank.formats.maptoml import write_map  # noqa: E402
from facebank.register import register  # noqa: E402

STABLE = ["ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop"]
FACE_VERTICES = 9409  # ICT-FaceKit: vertices 0..9408 are the face (no eyeballs, teeth, back of head)

# marker -> 68-point landmark index (Multi-PIE order; subject's left = +X)
LANDMARK_PAIRS = {
    "NoseHead": 30,         # nose tip
    "NoseTop": 27,          # nose bridge, between the eyes
    "NoseHead_L": 35,       # left nostril wing
    "NoseHead_R": 31,
    "Mouth_Up": 51,         # upper lip, centre top
    "Mouth_Down": 57,       # lower lip, centre bottom
    "Mouth_Lend": 54,       # mouth corners
    "Mouth_Rend": 48,
    "Leyebrow_Inside": 22,  # brows
    "Reyebrow_Inside": 21,
    "Leyebrow_M": 24,
    "Reyebrow_M": 19,
    "Leyebrow_Outside": 26,
    "Reyebrow_Outside": 17,
}
CHIN_FRONT_VERTEX = 963  # ICT midline, 2.5 cm below the lower lip, front of the chin


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_shared = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"
    ap.add_argument("--shared", type=Path, default=default_shared, help="folder holding ict-facekit/, animface/")
    ap.add_argument("-o", "--out", type=Path, default=REPO / "examples" / "animface-ict.toml")
    args = ap.parse_args()

    ict = args.shared / "ict-facekit"
    anim = args.shared / "animface"
    bank = load_bank(ict, neutral="generic_neutral_mesh")
    landmarks = json.loads((ict / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    cheeks = read_c3d(anim / "CheeksMoCap.c3d")
    brows = read_c3d(anim / "EyebrowsMoCap.c3d")

    V = bank.neutral
    assert V[landmarks[45], 0] > 0 > V[landmarks[36], 0], "ICT: +X should be the subject's left"
    assert V[landmarks[30], 2] > V[landmarks[27], 2], "ICT: +Z should point forward"
    names = cheeks.names
    i_l, i_r = names.index("Leye_Outside"), names.index("Reye_Outside")
    assert cheeks.positions[0, i_l, 0] > cheeks.positions[0, i_r, 0], "AnimFace: L markers at larger X"

    pairs = {m: int(landmarks[i]) for m, i in LANDMARK_PAIRS.items()}
    pairs["Chin"] = CHIN_FRONT_VERTEX
    reg = register(bank, names, cheeks.positions[0], pairs, units="cm", marker_units=cheeks.units,
                   region=np.arange(FACE_VERTICES), stable=STABLE, warp=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # the AnimFace takes are expressive passages, not a full range of motion: bound the gains to
        # [0.5, 2] so a shape the performer barely visits is not blown up to the bank's full extent
        mmap = calibrate(bank, reg.marker_map, [cheeks, brows], limits=(0.5, 2.0))
    for w in caught:
        print(f"calibrate: {w.message}")

    # -- check ---------------------------------------------------------------------------------------
    print(f"similarity: scale {reg.scale:.3f} (performer -> ICT), correspondence RMS "
          f"{reg.correspondence_rms:.2f} cm, marker-to-surface RMS {reg.rms:.2f} cm")
    tab = calibration_table(bank, mmap, [cheeks, brows])
    binding = mmap.bind(bank)
    deltas = np.linalg.norm(binding.points(bank.deltas), axis=2)  # (N, K) cm
    print(f"{'marker':<18}{'dist cm':>8}  {'gain x y z':<20} moved most by")
    for k, n in enumerate(binding.names):
        top = np.argsort(deltas[:, k])[::-1][:3]
        movers = ", ".join(f"{bank.names[i]} {deltas[i, k]:.2f}" for i in top)
        g = " ".join(f"{x:.2f}" for x in tab["gain"][k])
        print(f"{n:<18}{reg.distance[k]:>8.2f}  {g:<20} {movers}")

    header = (
        "AnimFace markers (41) -> ICT-FaceKit generic neutral mesh, made by examples/make_animface_map.py\n"
        "(registration from frame 0 of CheeksMoCap, calibration on CheeksMoCap + EyebrowsMoCap).\n"
        "Derived from the AnimFace motion capture (bigoMay/AnimFace, Miguel Ramos Carretero, Bournemouth\n"
        "University 2019), licensed CC BY-SA 4.0; this map carries the same license and attribution.")
    path = write_map(args.out, mmap, header=header)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
