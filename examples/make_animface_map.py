"""Make examples/animface-ict.toml: the 41 AnimFace markers bound to the ICT-FaceKit head, calibrated.

The same as the two commands (which is all a new performer needs):

    facebank register ../shared/data/animface/CheeksMoCap.c3d --bank ../shared/data/ict-facekit \\
        --neutral generic_neutral_mesh --pairs examples/animface-ict-pairs.toml -o examples/animface-ict.toml
    facebank calibrate examples/animface-ict.toml ../shared/data/animface/CheeksMoCap.c3d \\
        ../shared/data/animface/EyebrowsMoCap.c3d --character examples/animface-ict-character.toml \\
        -o examples/animface-ict.toml

1. Orientation. Both the ICT neutral and the AnimFace takes are Y up, +Z forward (the nose tip has the
   largest Z) and +X on the subject's left, so markers pair with vertices without a mirror (checked).
2. Registration (``register.register_take``) from the density neutral of CheeksMoCap (stabilised on the
   forehead row and nose bridge, 6 Hz zero-phase low-pass, per-marker mean shift with a 3 mm Gaussian
   from frame 0): a similarity (Umeyama) from the pairs in examples/animface-ict-pairs.toml, no warp, no
   snapping; every marker bound to the closest point of the face region (vertices 0..9408).
3. Calibration (``calibrate.fit_ratios``) on both takes: one performer/character motion ratio per marker,
   by alternating exact solves (L1 prior 0.03 cm^2, six rigid nuisance columns, the character's
   leave-outs and bounds read from examples/animface-ict-character.toml) and closed-form ratios within
   [0.5, 2], mirror pairs sharing one, pulled (1 mm) toward 1 and then toward the typical ratio of the
   markers the takes move. No per-axis gains.
4. Check: per marker, the distance to the surface, the ratio and the expressions that move its bound
   point most are printed; they should name the region's shapes.

    python examples/make_animface_map.py [--shared ../shared/data] [-o examples/animface-ict.toml]
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
try:
    import facebank  # noqa: F401
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

from facebank import load_bank  # noqa: E402
from facebank.calibrate import fit_ratios  # noqa: E402
from facebank.formats.c3d import read_c3d  # noqa: E402
from facebank.formats.maptoml import write_map  # noqa: E402
from facebank.register import read_pairs, register_take  # noqa: E402

EXAMPLES = REPO / "examples"
L1 = 0.03            # cm^2 = 3 mm^2
LOWPASS_HZ = 6.0
BANDWIDTH_MM = 3.0


def character_bank(ict: Path):
    """ICT-FaceKit as the example character solves it: the character file's leave_out and [bounds]."""
    spec = tomllib.loads((EXAMPLES / "animface-ict-character.toml").read_text())
    bank = load_bank(ict, neutral="generic_neutral_mesh")
    drop = set(spec["bank"].get("leave_out", []))
    bank = bank.subset([n for n in bank.names if n not in drop])
    lo, hi = bank.lo.copy(), bank.hi.copy()
    for n, b in spec.get("bounds", {}).items():
        i = bank.index(n)
        lo[i], hi[i] = b.get("lo", lo[i]), b.get("hi", hi[i])
    return bank.with_bounds(lo=lo, hi=hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_shared = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"
    ap.add_argument("--shared", type=Path, default=default_shared, help="folder holding ict-facekit/, animface/")
    ap.add_argument("-o", "--out", type=Path, default=EXAMPLES / "animface-ict.toml")
    args = ap.parse_args()

    ict = args.shared / "ict-facekit"
    anim = args.shared / "animface"
    bank = character_bank(ict)
    cheeks = read_c3d(anim / "CheeksMoCap.c3d")
    brows = read_c3d(anim / "EyebrowsMoCap.c3d")
    pairs = read_pairs(EXAMPLES / "animface-ict-pairs.toml", bank_path=ict)

    V = bank.neutral
    lm = [v for n, v in pairs.vertices.items() if n in ("Mouth_Lend", "Mouth_Rend")]
    assert V[lm[0], 0] > 0 > V[lm[1], 0], "ICT: +X should be the subject's left"
    names = cheeks.names
    i_l, i_r = names.index("Leye_Outside"), names.index("Reye_Outside")
    assert cheeks.positions[0, i_l, 0] > cheeks.positions[0, i_r, 0], "AnimFace: L markers at larger X"

    reg = register_take(bank, cheeks, pairs, lowpass_hz=LOWPASS_HZ, bandwidth_mm=BANDWIDTH_MM)
    fit = fit_ratios(bank, reg.marker_map, [cheeks, brows], l1=L1, rigid=True, lowpass_hz=LOWPASS_HZ,
                     bandwidth_mm=BANDWIDTH_MM)

    # -- check ---------------------------------------------------------------------------------------
    print(f"similarity: scale {reg.scale:.3f} (performer -> ICT), pair RMS {reg.correspondence_rms:.2f} cm, "
          f"marker-to-surface RMS {reg.rms:.2f} cm; ratios in {len(fit.history)} alternations "
          f"({'converged' if fit.converged else 'iteration limit'})")
    binding = fit.marker_map.bind(bank)
    deltas = np.linalg.norm(binding.points(bank.deltas), axis=2)  # (N, K) cm
    print(f"{'marker':<18}{'dist cm':>8}{'ratio':>7}  moved most by")
    for k, n in enumerate(binding.names):
        top = np.argsort(deltas[:, k])[::-1][:3]
        movers = ", ".join(f"{bank.names[i]} {deltas[i, k]:.2f}" for i in top)
        print(f"{n:<18}{reg.distance[k]:>8.2f}{fit.ratios[k]:>7.2f}  {movers}")

    header = (
        "AnimFace markers (41) -> ICT-FaceKit generic neutral mesh, made by examples/make_animface_map.py\n"
        "(registration from the density neutral of CheeksMoCap, motion ratios fitted on CheeksMoCap +\n"
        "EyebrowsMoCap). Derived from the AnimFace motion capture (bigoMay/AnimFace, Miguel Ramos Carretero,\n"
        "Bournemouth University 2019), licensed CC BY-SA 4.0; this map carries the same license and attribution.")
    path = write_map(args.out, fit.marker_map, header=header)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
