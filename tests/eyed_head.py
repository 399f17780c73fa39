"""A small bank folder with drawing parts, for the looks, report and viewer tests: OBJs with ``usemtl``
groups as ICT-FaceKit's (a face, two eyeballs, teeth and an eyelash card in front of the left eye) and
gaze shapes that move only the face (the lids), as ICT-FaceKit's do. ``write_eyed_head`` returns the folder.

Layout (cm, +x the character's left, +z out of the face): the face a 12 x 12 grid at z = 0; eyeballs of
radius 1 centred at (+-2, 1.5, 0.4); the teeth a box below at y = -2.5; the lash card a quad at z = 1.6
over the left eye.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

EYE_CENTRES = {"left": np.array([2.0, 1.5, 0.4]), "right": np.array([-2.0, 1.5, 0.4])}
EYE_RADIUS = 1.0


def _grid(n=13, size=12.0):
    u = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(u, u)
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    q = [(r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c) for r in range(n - 1) for c in range(n - 1)]
    return v, q


def _sphere(centre, radius, n_lat=12, n_lon=16):
    """A UV sphere, poles on the z axis (the front pole at +z), quads counter-clockwise seen from outside."""
    v = [centre + (0, 0, radius)]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            v.append(centre + radius * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)]))
    v.append(centre + (0, 0, -radius))
    ring = lambda i, j: 1 + (i - 1) * n_lon + j % n_lon  # noqa: E731
    f = [(0, ring(1, j), ring(1, j + 1)) for j in range(n_lon)]
    f += [(ring(i, j), ring(i + 1, j), ring(i + 1, j + 1), ring(i, j + 1)) for i in range(1, n_lat - 1)
          for j in range(n_lon)]
    last = len(v) - 1
    f += [(ring(n_lat - 1, j + 1), ring(n_lat - 1, j), last) for j in range(n_lon)]
    return np.array(v), f


def _box(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], float)
    f = [(4, 5, 6, 7), (1, 0, 3, 2), (0, 4, 7, 3), (5, 1, 2, 6), (3, 7, 6, 2), (0, 1, 5, 4)]
    return v, f


def parts():
    """[(material, positions (P, 3), polygons as local index tuples)] in file order."""
    eye_l, eye_r = (_sphere(EYE_CENTRES[s], EYE_RADIUS) for s in ("left", "right"))
    return [("M_Face", *_grid()), ("M_ScleraLeft", *eye_l), ("M_ScleraRight", *eye_r),
            ("M_Teeth", *_box((-1.5, -3.0, 0.2), (1.5, -2.2, 0.9))),
            ("M_EyeLashes", np.array([[1.0, 1.0, 1.6], [3.0, 1.0, 1.6], [3.0, 2.0, 1.6], [1.0, 2.0, 1.6]]),
             [(0, 1, 2, 3)])]


def write_eyed_head(folder: Path, *, gaze_moves_eyes: bool = False) -> Path:
    """The bank folder: neutral.obj and eyeLookOut_L, eyeLookIn_R, jawOpen (the teeth down 1 cm).

    ``gaze_moves_eyes``: the gaze shapes shift the eyeballs too (a bank whose shapes turn the eyes)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ps = parts()
    offsets = np.cumsum([0] + [len(p[1]) for p in ps])
    neutral = np.concatenate([p[1] for p in ps])
    span = {name: (offsets[i], offsets[i + 1]) for i, (name, _, _) in enumerate(ps)}
    face_lines = []
    for (name, _, polys), o in zip(ps, offsets):
        face_lines.append(f"usemtl {name}")
        face_lines += ["f " + " ".join(str(o + k + 1) for k in poly) for poly in polys]

    def write(stem, pos):
        body = "\n".join(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in pos)
        (folder / f"{stem}.obj").write_text("mtllib head.mtl\n" + body + "\n" + "\n".join(face_lines) + "\n")

    write("neutral", neutral)
    lids = np.flatnonzero((np.abs(np.abs(neutral[:, 0]) - 2) < 1.1) & (np.abs(neutral[:, 1] - 2.5) < 1.1))
    lids = lids[lids < span["M_Face"][1]]
    for stem, sign in (("eyeLookOut_L", 1.0), ("eyeLookIn_R", 1.0)):
        pos = neutral.copy()
        pos[lids, 0] += 0.1 * sign
        if gaze_moves_eyes:
            a, b = span["M_ScleraLeft"] if stem.endswith("_L") else span["M_ScleraRight"]
            pos[a:b, 0] += 0.3
        write(stem, pos)
    pos = neutral.copy()
    a, b = span["M_Teeth"]
    pos[a:b, 1] -= 1.0
    write("jawOpen", pos)
    return folder


def vertex_span(name: str) -> tuple[int, int]:
    """[start, stop) of a part's vertices in the bank."""
    ps = parts()
    offsets = np.cumsum([0] + [len(p[1]) for p in ps])
    i = [p[0] for p in ps].index(name)
    return int(offsets[i]), int(offsets[i + 1])
