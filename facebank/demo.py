"""The embedded demo: a procedural character, its marker map and a scripted take, with no external file.

``facebank demo`` and the tests use it to run the whole path (take -> binding -> solve -> rebuild) on a
known answer: the take is generated from ``true_weights``, so a solve can be scored against them.

Frame of the model: units cm, origin at the head centre, +y up, +z out of the face, +x towards the
character's left (so ``_L`` shapes and markers sit at x > 0). The mesh is exactly mirror-symmetric across
x = 0 (vertex, face and triangle lists included), so every ``_L`` shape mirrors its ``_R`` partner.
Geometry is built in float64 and stored float32 (``Bank``); the take is float32 in mm, as a tracker gives it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bank import Bank
from .binding import Binding, MarkerEntry, MarkerMap
from .errors import FacebankError
from .take import Take

__all__ = ["Demo", "build_demo", "demo_bank", "demo_map", "demo_take", "demo_script", "demo_head_pose",
           "DEMO_EXPRESSIONS"]

# Half-axes of the base ellipsoid (cm): a head about 15.6 cm wide, 23 cm chin to crown, 19.6 cm deep.
_A, _B, _C = 7.8, 11.5, 9.8
# Jaw hinge (temporomandibular joint), on the x axis through this (y, z) point, and the lip line it opens at.
_HINGE = (-1.5, 0.5)
_LIP_LINE = np.arctan2(-6.6 - _HINGE[0], 9.3 - _HINGE[1])
_JAW_OPEN_RAD = 0.16
# The fields below are sketched small; at weight 1 a shape is the extreme pose, so all but the jaw
# opening and the blink (whose travel is set by the anatomy) are scaled up by this much.
_SCALE = 1.3
_UNSCALED = ("jawOpen", "eyeBlink_L", "eyeBlink_R")

#: The demo's expressions, in bank order (ARKit names).
DEMO_EXPRESSIONS: tuple[str, ...] = (
    "jawOpen", "jawLeft", "jawRight",
    "mouthSmile_L", "mouthSmile_R", "mouthFrown_L", "mouthFrown_R",
    "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R",
    "mouthLowerDown_L", "mouthLowerDown_R", "mouthPucker", "mouthFunnel", "mouthLeft", "mouthRight",
    "eyeBlink_L", "eyeBlink_R", "eyeWide_L", "eyeWide_R",
    "browInnerUp_L", "browInnerUp_R", "browDown_L", "browDown_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "noseSneer_L", "noseSneer_R",
)


@dataclass(frozen=True, eq=False)
class Demo:
    """The demo character and a take of it.

    Attributes
    ----------
    bank : Bank
        The head: V vertices, N expressions, model units cm.
    marker_map : MarkerMap
        K markers, units "cm"; most bound to a vertex, lips and eyelids to a triangle + barycentric.
    take : Take
        The performance as a tracker gives it: positions (T, K, 3) float32 in mm at ``take.rate`` Hz, white
        noise, NaN where a marker is occluded. Frame 0 is the neutral face and has no gaps.
    true_weights : ndarray of shape (T, N), float64
        The weights that generated the take, in [0, 1]; row 0 is all zero.
    head_pose : ndarray of shape (T, 4, 4), float64, or None
        Rigid head motion in the take, mapping model positions converted to mm (homogeneous) to take
        positions; identity at frame 0. None when the head is held still (the take is then in the model
        frame, in mm).
    """

    bank: Bank
    marker_map: MarkerMap
    take: Take
    true_weights: np.ndarray
    head_pose: np.ndarray | None

    @property
    def binding(self) -> Binding:
        """The marker map bound to the bank, K markers in map order."""
        return self.marker_map.bind(self.bank)


# --------------------------------------------------------------------------------------------- mesh

def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _blob(u: np.ndarray, y: np.ndarray, cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
    return np.exp(-0.5 * (((u - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _pair(x, y, cx, cy, sx, sy):
    """The same blob on both sides of the face (cx > 0)."""
    return _blob(x, y, cx, cy, sx, sy) + _blob(x, y, -cx, cy, sx, sy)


def _sphere(cols: int, rows: int):
    """Unit directions of a UV sphere, mirror-exact across x = 0, and its polygons (CSR).

    Vertex order: top pole, rings 1..rows-1 of ``cols`` vertices (column 0 faces +z), bottom pole.
    """
    theta = np.pi * np.arange(1, rows) / rows
    half = cols // 2
    phi = 2.0 * np.pi * np.arange(half + 1) / cols
    sx = np.empty(cols)
    sx[: half + 1] = np.sin(phi)
    sx[half + 1:] = -sx[1:half][::-1]  # column cols - j mirrors column j, bit for bit
    cz = np.empty(cols)
    cz[: half + 1] = np.cos(phi)
    cz[half + 1:] = cz[1:half][::-1]
    sx[0] = 0.0
    sx[half] = 0.0
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * sx, np.broadcast_to(ct, (rows - 1, cols)), st * cz], axis=-1).reshape(-1, 3)
    dirs = np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    signed = np.where(np.arange(cols) <= half, np.arange(cols), np.arange(cols) - cols) / cols
    uv_ring = np.stack([np.broadcast_to(0.5 + signed, (rows - 1, cols)),
                        np.broadcast_to(1.0 - theta[:, None] / np.pi, (rows - 1, cols))], axis=-1)
    uvs = np.concatenate([[[0.5, 1.0]], uv_ring.reshape(-1, 2), [[0.5, 0.0]]])

    def vid(i, j):  # ring i (1..rows-1), column j
        return 1 + (i - 1) * cols + (j % cols)

    j = np.arange(cols)
    top = np.stack([np.zeros(cols, int), vid(1, j), vid(1, j + 1)], axis=1)
    last = len(dirs) - 1
    bottom = np.stack([vid(rows - 1, j), np.full(cols, last), vid(rows - 1, j + 1)], axis=1)
    i = np.arange(1, rows - 1)[:, None]
    a, b, c, d = vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)
    quads = np.stack([a, b, c, d], axis=-1)
    # On the x < 0 half start each quad one corner later, so the fan diagonal mirrors the x > 0 half's.
    right = np.broadcast_to(j >= half, a.shape)
    quads[right] = np.roll(quads[right], -1, axis=-1)
    sizes = np.concatenate([np.full(cols, 3), np.full(quads.shape[0] * cols, 4), np.full(cols, 3)])
    fverts = np.concatenate([top.ravel(), quads.reshape(-1), bottom.ravel()])
    return dirs, sizes, fverts, uvs


def _head(dirs: np.ndarray) -> np.ndarray:
    """Neutral positions (V, 3), cm: the ellipsoid with nose, brow ridge, eye sockets, lips and chin."""
    base = dirs * np.array([_A, _B, _C])
    normal = base / np.array([_A, _B, _C]) ** 2
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    x, y, z = base.T
    front = _smoothstep((z - 1.0) / 3.0)
    # Nose: a ridge from the bridge (0.5 cm high) to the tip (2.2 cm), wider towards the base, plus wings.
    rise = 0.5 + 1.7 * _smoothstep((1.5 - y) / 5.0)
    drop = np.where(y < -3.5, np.exp(-0.5 * ((y + 3.5) / 0.45) ** 2), 1.0)
    width = 0.45 + 0.35 * _smoothstep((1.0 - y) / 4.5)
    nose = rise * drop * np.exp(-0.5 * (x / width) ** 2) * _smoothstep((2.0 - y) / 1.0)
    nose = nose + 0.55 * _pair(x, y, 1.3, -4.0, 0.5, 0.45)
    brow = 0.55 * np.exp(-0.5 * ((y - 2.3) / 0.6) ** 2) * np.exp(-((x / 4.8) ** 4))
    sockets = -0.9 * _pair(x, y, 3.2, 0.9, 1.3, 0.9) + 0.35 * _pair(x, y, 3.2, 0.85, 0.85, 0.55)
    cheekbones = 0.5 * _pair(x, y, 4.6, -1.2, 1.4, 1.0)
    lips = (0.45 * _blob(x, y, 0.0, -6.15, 2.0, 0.35) + 0.5 * _blob(x, y, 0.0, -7.05, 1.8, 0.4)
            - 0.25 * _blob(x, y, 0.0, -6.6, 2.4, 0.12))
    chin = 0.8 * _blob(x, y, 0.0, -9.6, 1.8, 1.0)
    height = (nose + brow + sockets + cheekbones + lips + chin) * front
    # The lower face sits forward of the ellipsoid (a human jaw is not a sphere's underside).
    jaw_forward = 1.8 * _smoothstep((-2.0 - y) / 7.0) * _smoothstep((-12.0 - y) / -2.5) * front
    pos = base + normal * height[:, None]
    pos[:, 2] += jaw_forward
    return pos


# ------------------------------------------------------------------------------------- expressions

def _jaw_mask(p: np.ndarray) -> np.ndarray:
    """How much each vertex follows the mandible: below the lip line seen from the hinge, front half."""
    ang = np.arctan2(p[:, 1] - _HINGE[0], p[:, 2] - _HINGE[1])
    below = 1.0 / (1.0 + np.exp(-(_LIP_LINE - ang) / 0.025))
    # The mandible ends at the hinge: the neck behind it stays.
    return below * _smoothstep((ang + 2.1) / 0.4) * _smoothstep((p[:, 2] - _HINGE[1] + 1.5) / 2.0)


def _expressions(p: np.ndarray) -> dict[str, np.ndarray]:
    """Deltas (V, 3), cm, of every demo expression on neutral positions ``p`` (V, 3)."""
    x, y, z = p.T
    front = _smoothstep((z - 1.0) / 3.0)
    base_normal = p / np.array([_A, _B, _C]) ** 2
    base_normal /= np.linalg.norm(base_normal, axis=1, keepdims=True)
    out: dict[str, np.ndarray] = {}

    def move(*parts):  # sum of blob-weighted constant displacements, on the face only
        d = np.zeros_like(p)
        for weight, vec in parts:
            d += (weight * front)[:, None] * np.asarray(vec, dtype=np.float64)
        return d

    jaw = _jaw_mask(p)[:, None]
    hy, hz = _HINGE
    c, s = np.cos(_JAW_OPEN_RAD), np.sin(_JAW_OPEN_RAD)
    ry, rz = y - hy, z - hz
    # Opening turns the chin down and back about the hinge (x) axis.
    rot = np.stack([np.zeros_like(x), c * ry - s * rz - ry, s * ry + c * rz - rz], axis=1)
    out["jawOpen"] = jaw * rot
    # Sideways the mandible slides on one condyle while the other comes forward: chin out and a bit down.
    for name, side in (("jawLeft", 1.0), ("jawRight", -1.0)):
        out[name] = jaw * np.array([0.7 * side, -0.1, 0.15])
    mouth = _blob(x, y, 0.0, -6.6, 1.6, 0.9)
    out["mouthPucker"] = move((mouth, (0.0, 0.0, 0.7))) + (mouth * front * -0.3 * x / 1.6)[:, None] * [1, 0, 0]
    upper, lower = _blob(x, y, 0.0, -6.15, 1.5, 0.5), _blob(x, y, 0.0, -7.05, 1.5, 0.5)
    out["mouthFunnel"] = (move((upper, (0.0, 0.3, 0.45)), (lower, (0.0, -0.3, 0.45)))
                          + ((upper + lower) * front * -0.1 * x / 1.5)[:, None] * [1, 0, 0])

    per_side: dict[str, list[np.ndarray]] = {}
    for sgn in (1.0, -1.0):
        u = sgn * x  # lateral coordinate towards this side

        def blob(cx, cy, sx, sy):
            return _blob(u, y, cx, cy, sx, sy)

        corner = blob(2.55, -6.6, 0.9, 0.7)
        sides = {
            "mouthSmile": move((corner, (0.35 * sgn, 0.55, -0.25)),
                                (blob(3.8, -3.8, 1.3, 1.1), (0.1 * sgn, 0.35, 0.2)),
                                (blob(3.2, 0.3, 0.8, 0.3), (0.0, 0.1, 0.0))),
            # Depressor anguli: the corner drops and the skin below it bunches (the chin bulges).
            "mouthFrown": move((corner, (0.1 * sgn, -0.65, -0.05)),
                                (blob(2.4, -8.0, 1.0, 0.9), (0.0, -0.2, 0.2))),
            "mouthStretch": move((blob(2.55, -6.6, 1.1, 0.8), (0.55 * sgn, -0.25, -0.2)),
                                  (blob(3.5, -8.5, 1.5, 1.2), (0.15 * sgn, -0.2, 0.0))),
            "mouthUpperUp": move((blob(1.2, -6.1, 0.8, 0.45), (0.0, 0.5, 0.2)),
                                  (blob(2.0, -5.0, 0.8, 0.8), (0.05 * sgn, 0.15, 0.05))),
            "mouthLowerDown": move((blob(1.2, -7.1, 0.8, 0.5), (0.0, -0.5, 0.15)),
                                    (blob(1.5, -8.6, 0.9, 0.8), (0.0, -0.15, 0.0))),
            # The upper lid slides down over the eyeball to meet the lower lid, which rises a little.
            "eyeBlink": move((blob(3.2, 1.35, 0.95, 0.45), (0.0, -0.85, 0.2)),
                              (blob(3.2, 0.4, 0.9, 0.3), (0.0, 0.15, 0.0))),
            # Widening retracts the upper lid up and back under the brow fold.
            "eyeWide": move((blob(3.2, 1.6, 1.1, 0.55), (0.0, 0.4, -0.3)),
                             (blob(3.2, 0.4, 0.9, 0.3), (0.0, -0.15, -0.05))),
            "browInnerUp": move((blob(1.5, 2.7, 0.9, 0.9), (0.05 * sgn, 0.65, 0.05)),
                                 (blob(1.2, 4.2, 1.2, 1.2), (0.0, 0.2, 0.0))),
            # The corrugator pulls the brow down and in, towards the nose.
            "browDown": move((blob(2.6, 2.6, 1.6, 0.8), (-0.3 * sgn, -0.5, 0.1)),
                              (blob(0.8, 1.6, 0.6, 0.6), (-0.05 * sgn, -0.1, 0.05))),
            "browOuterUp": move((blob(4.6, 2.7, 1.1, 0.9), (0.05 * sgn, 0.6, 0.0))),
            # Orbicularis oculi: the cheek rises into the lower lid and the outer eye corner bunches in.
            "cheekSquint": move((blob(3.8, -1.2, 1.2, 0.9), (0.0, 0.3, 0.1)),
                                 (blob(3.2, 0.35, 0.9, 0.3), (0.0, 0.2, 0.0)),
                                 (blob(4.5, 0.7, 0.6, 0.6), (-0.2 * sgn, 0.1, 0.0))),
            "noseSneer": move((blob(1.3, -4.1, 0.6, 0.6), (0.05 * sgn, 0.35, 0.05)),
                               (blob(1.0, -2.2, 0.6, 0.9), (0.0, 0.2, 0.05)),
                               (blob(1.3, -5.9, 0.7, 0.4), (0.0, 0.15, 0.05))),
        }
        # The cheek inflates along its surface normal.
        sides["cheekPuff"] = (0.9 * blob(3.6, -5.6, 1.4, 1.4) * front)[:, None] * base_normal
        for key, d in sides.items():
            per_side.setdefault(key, []).append(d)
    for key, (left, right) in per_side.items():
        out[key + "_L"], out[key + "_R"] = left, right
    # Shifting the mouth sideways stretches the lips over the teeth: they flatten back.
    for name, side in (("mouthLeft", 1.0), ("mouthRight", -1.0)):
        out[name] = move((_blob(x, y, 0.0, -6.6, 2.2, 1.0), (0.5 * side, 0.0, -0.2)))
    return out


def demo_bank(*, resolution: tuple[int, int] = (96, 80)) -> Bank:
    """The demo character alone: a head mesh (cm) and the ``DEMO_EXPRESSIONS``.

    Parameters
    ----------
    resolution : (columns, rows)
        Columns around the head (even, >= 16) and latitude bands pole to pole (>= 8); the default gives
        V = 7,586 vertices, about 0.5 cm apart on the face. The UV seam runs down the back of the head.
    """
    cols, rows = (int(r) for r in resolution)
    if cols < 16 or cols % 2 or rows < 8:
        raise FacebankError(f"demo resolution: expected an even column count >= 16 and >= 8 rows, "
                            f"got {cols} x {rows}")
    dirs, sizes, fverts, uvs = _sphere(cols, rows)
    neutral = _head(dirs)
    fields = _expressions(neutral)
    deltas = np.stack([fields[n] * (1.0 if n in _UNSCALED else _SCALE) for n in DEMO_EXPRESSIONS])
    return Bank(names=DEMO_EXPRESSIONS, neutral=neutral, deltas=deltas, face_sizes=sizes,
                face_vertices=fverts, uvs=uvs, source=f"<demo head {cols}x{rows}>")


# --------------------------------------------------------------------------------------------- map

# (name, x, y, weight, on a triangle?) for the markers at x >= 0; "_L" ones are mirrored to "_R".
_MARKERS = (
    ("Forehead_M", 0.0, 5.8, 0.5, False),
    ("Forehead_L", 3.2, 5.3, 0.5, False),
    ("Temple_L", 6.3, 1.8, 0.5, False),
    ("Nose_Bridge", 0.0, 0.9, 0.5, False),
    ("Brow_L_Inner", 1.6, 2.6, 1.0, False),
    ("Brow_L_Mid", 3.2, 2.95, 1.0, False),
    ("Brow_L_Outer", 4.7, 2.65, 1.0, False),
    ("Eyelid_L_Upper", 3.2, 1.4, 1.0, True),
    ("Eyelid_L_Upper_Outer", 3.9, 1.3, 1.0, True),
    ("Eyelid_L_Lower", 3.2, 0.35, 1.0, True),
    ("Eye_L_Outer", 4.5, 0.8, 1.0, False),
    ("Cheek_L_Upper", 4.3, -1.3, 1.0, False),
    ("Cheek_L", 3.8, -5.0, 1.0, False),
    ("Nose_Tip", 0.0, -3.5, 1.0, False),
    ("Nostril_L", 1.35, -4.05, 1.0, False),
    ("NasoLabial_L", 2.2, -5.0, 1.0, False),
    ("Lip_Upper", 0.0, -6.15, 1.0, True),
    ("Lip_L_Upper", 1.3, -6.2, 1.0, True),
    ("Mouth_L", 2.6, -6.6, 1.0, True),
    ("Lip_L_Lower", 1.3, -7.0, 1.0, True),
    ("Lip_Lower", 0.0, -7.05, 1.0, True),
    ("Mouth_L_Lower", 2.7, -7.8, 1.0, False),
    ("Chin", 0.0, -9.5, 1.0, False),
    ("Chin_L", 1.8, -8.9, 1.0, False),
    ("Jaw_L", 4.3, -8.2, 1.0, False),
)


def _surface_point(bank: Bank, x: float, y: float, on_triangle: bool):
    """Where the face seen from the front (+z) passes (x, y): the nearest vertex index, or a
    (triangle, barycentric) pair for the front-facing triangle that holds the point."""
    p = bank.neutral.astype(np.float64)
    if not on_triangle:
        d = np.where(p[:, 2] > 0.0, (p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2, np.inf)
        return int(np.argmin(d))
    tri = bank.triangles
    q = p[tri]  # (F, 3, 3)
    e1, e2 = q[:, 1, :2] - q[:, 0, :2], q[:, 2, :2] - q[:, 0, :2]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    front = (q[:, :, 2] > 0.0).all(axis=1) & (det > 1e-12)  # front-facing as seen from +z
    r = np.array([x, y]) - q[:, 0, :2]
    with np.errstate(divide="ignore", invalid="ignore"):
        b1 = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / det
        b2 = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / det
    bary = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    score = np.where(front, bary.min(axis=1), -np.inf)
    f = int(np.argmax(score))
    b = np.clip(bary[f], 0.0, None)
    b /= b.sum()
    return tuple(int(v) for v in tri[f]), tuple(float(v) for v in b)


def _right(name: str) -> str:
    """The right-side twin of a left marker name: "Brow_L_Inner" -> "Brow_R_Inner", "Mouth_L" -> "Mouth_R"."""
    parts = name.split("_")
    return "_".join("R" if p == "L" else p for p in parts)


def demo_map(bank: Bank) -> MarkerMap:
    """A facial mocap marker set of K = 44 markers on the demo head, units "cm".

    Forehead, temples and nose bridge are the stable markers (weight 0.5); brows, eyelids, cheeks, nose,
    lips, mouth corners, chin and jaw carry the expressions (weight 1). Eyelids and lips are bound to a
    triangle with barycentric coordinates, the rest to the nearest vertex. Every gain is 1.
    """
    entries = []
    for name, x, y, weight, on_tri in _MARKERS:
        for label, sx in ((name, x), (_right(name), -x)) if x > 0 else ((name, x),):
            where = _surface_point(bank, sx, y, on_tri)
            if on_tri:
                entries.append(MarkerEntry(label, triangle=where[0], barycentric=where[1], weight=weight))
            else:
                entries.append(MarkerEntry(label, vertex=where, weight=weight))
    return MarkerMap(markers=tuple(entries), units="cm", source="<demo map>")


# ------------------------------------------------------------------------------------------ script

# Gestures of the scripted performance: shape -> peak weight. Names absent from a bank are skipped.
_GESTURES: tuple[dict[str, float], ...] = (
    {"mouthSmile_L": 0.8, "mouthSmile_R": 0.75, "cheekSquint_L": 0.4, "cheekSquint_R": 0.35},
    {"mouthSmile_L": 0.7, "cheekSquint_L": 0.3, "mouthLeft": 0.3},
    {"mouthSmile_R": 0.7, "mouthRight": 0.3, "mouthStretch_L": 0.2},
    {"browInnerUp_L": 0.9, "browInnerUp_R": 0.85, "browOuterUp_L": 0.8, "browOuterUp_R": 0.75,
     "eyeWide_L": 0.7, "eyeWide_R": 0.7, "jawOpen": 0.35, "mouthFunnel": 0.2},
    {"browDown_L": 0.8, "browDown_R": 0.7, "noseSneer_L": 0.5, "noseSneer_R": 0.45,
     "mouthFrown_L": 0.4, "mouthFrown_R": 0.4},
    {"browInnerUp_L": 0.7, "browInnerUp_R": 0.7, "mouthFrown_L": 0.7, "mouthFrown_R": 0.6,
     "mouthLowerDown_L": 0.2, "mouthLowerDown_R": 0.2},
    {"noseSneer_L": 0.8, "noseSneer_R": 0.5, "mouthUpperUp_L": 0.6, "mouthUpperUp_R": 0.4, "browDown_L": 0.3},
    {"mouthPucker": 0.9},
    {"mouthFunnel": 0.8, "jawOpen": 0.25},
    {"cheekPuff_L": 0.8, "cheekPuff_R": 0.8},
    {"jawLeft": 0.8},
    {"jawRight": 0.8},
    {"mouthStretch_L": 0.8, "mouthStretch_R": 0.75, "mouthLowerDown_L": 0.5, "mouthLowerDown_R": 0.5,
     "mouthUpperUp_L": 0.3, "mouthUpperUp_R": 0.3},
    {"eyeBlink_L": 1.0, "cheekSquint_L": 0.4, "mouthSmile_L": 0.3},
    {"eyeBlink_R": 1.0, "cheekSquint_R": 0.4, "mouthSmile_R": 0.3},
    {"jawOpen": 0.8, "mouthStretch_L": 0.5, "mouthStretch_R": 0.5, "browInnerUp_L": 0.6,
     "browInnerUp_R": 0.6, "eyeWide_L": 0.5, "eyeWide_R": 0.5},
    {"mouthLeft": 0.6},
    {"mouthRight": 0.6},
)
_SPEECH = "speech"  # a gesture of its own: jaw chatter at the syllable rate, with lip visemes


def _envelope(t: np.ndarray, start: float, attack: float, hold: float, release: float) -> np.ndarray:
    """Attack / hold / release with smooth ramps; zero outside [start, start + attack + hold + release]."""
    up = _smoothstep((t - start) / attack)
    down = 1.0 - _smoothstep((t - start - attack - hold) / release)
    return up * down


def demo_script(names, frames: int, rate: float = 60.0, seed: int = 0) -> np.ndarray:
    """Scripted weight curves for a performance, seeded.

    Gestures (smile, surprise, anger, wink = blink + half smile, jaw sideways, pucker, speech...) follow
    one another on two overlapping tracks with attack / hold / release envelopes, with random left/right
    asymmetry; blinks come now and then; speech is jaw chatter at 3.5-5.5 syllables/s with lip visemes.
    Any name no gesture uses (for instance from another ARKit-style bank) gets a solo gesture of its own.
    The first 0.5 s are neutral (row 0 is exactly zero), so frame 0 can serve as the take's neutral.

    Parameters
    ----------
    names : sequence of str, length N
        Expression names; known ARKit names take part in the gestures.
    frames : int
        T, number of frames (>= 1).
    rate : float
        Frames per second.
    seed : int

    Returns
    -------
    weights : ndarray of shape (T, N), float64, in [0, 1]
    """
    names = tuple(str(n) for n in names)
    frames = int(frames)
    if frames < 1:
        raise FacebankError(f"demo script: frames must be >= 1, got {frames}")
    if not (np.isfinite(rate) and rate > 0):
        raise FacebankError(f"demo script: rate must be > 0, got {rate}")
    rng = np.random.default_rng([int(seed), 1])
    col = {n: i for i, n in enumerate(names)}
    t = np.arange(frames) / float(rate)
    duration = frames / float(rate)
    w = np.zeros((frames, len(names)))

    gestures: list = [g for g in _GESTURES if any(n in col for n in g)]
    used = {n for g in gestures for n in g}
    gestures += [{n: 0.8} for n in names if n not in used and not n.startswith("eyeBlink")]
    if "jawOpen" in col:
        gestures.append(_SPEECH)

    def add(name: str, amp: float, env: np.ndarray) -> None:
        if name in col:
            w[:, col[name]] += amp * env

    def speech(start: float) -> float:
        length = rng.uniform(1.5, 2.5)
        env = _envelope(t, start, 0.1, length - 0.25, 0.15)
        syll = rng.uniform(3.5, 5.5)
        wobble = 0.3 * np.sin(2 * np.pi * rng.uniform(0.3, 0.8) * t + rng.uniform(0, 2 * np.pi))
        chatter = np.maximum(0.0, np.sin(2 * np.pi * syll * (t - start) + wobble)) ** 1.5
        add("jawOpen", rng.uniform(0.3, 0.5), env * chatter)
        # Lip shapes between syllables: a few short visemes inside the segment.
        visemes = ["mouthFunnel", "mouthPucker", "mouthUpperUp_L", "mouthUpperUp_R",
                   "mouthLowerDown_L", "mouthLowerDown_R", "mouthStretch_L", "mouthStretch_R"]
        for _ in range(rng.integers(3, 7)):
            vstart = start + rng.uniform(0.0, max(length - 0.3, 0.01))
            amp = rng.uniform(0.2, 0.6)
            v = visemes[rng.integers(len(visemes))]
            add(v, amp, _envelope(t, vstart, 0.08, 0.06, 0.12))
            if v.endswith("_L") or v.endswith("_R"):  # lip shapes pair up, a little unevenly
                add(v[:-1] + ("R" if v.endswith("_L") else "L"), amp * rng.uniform(0.7, 1.0),
                    _envelope(t, vstart, 0.08, 0.06, 0.12))
        return length

    # Two tracks of gestures run side by side (a face does a brow raise while it talks), each gesture
    # starting while the track's previous one releases; each pass takes the gestures in a new order.
    cursors = [0.5 + rng.uniform(0.0, 0.3), 0.8 + rng.uniform(0.0, 0.6)]
    while min(cursors) < duration:
        for g in [gestures[i] for i in rng.permutation(len(gestures))]:
            k = int(np.argmin(cursors))
            cursor = cursors[k]
            if cursor >= duration:
                break
            if g is _SPEECH:
                cursors[k] += speech(cursor) * rng.uniform(0.8, 1.0)
                continue
            attack, hold, release = rng.uniform(0.15, 0.35), rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.45)
            env = _envelope(t, cursor, attack, hold, release)
            scale = rng.uniform(0.6, 1.0)
            for n, amp in g.items():
                add(n, amp * scale * rng.uniform(0.8, 1.0), env)
            cursors[k] += attack + hold + release * rng.uniform(0.2, 0.8)
    # Blinks: both eyes, now and then (about every 3 s), fast close and slower open.
    start = 0.5 + rng.exponential(1.5)
    while start < duration:
        env = _envelope(t, start, 0.07, rng.uniform(0.02, 0.08), 0.15)
        amp = rng.uniform(0.85, 1.0)
        add("eyeBlink_L", amp * rng.uniform(0.9, 1.0), env)
        add("eyeBlink_R", amp * rng.uniform(0.9, 1.0), env)
        start += 0.4 + rng.exponential(2.6)
    w[t < 0.5] = 0.0
    return np.clip(w, 0.0, 1.0)


# -------------------------------------------------------------------------------------------- take

def demo_head_pose(frames: int, rate: float = 60.0, seed: int = 0) -> np.ndarray:
    """Smooth small rigid head motion, shape (T, 4, 4), float64; identity at frame 0.

    Rotations of a few degrees about a pivot at the top of the neck and drifts of up to about 10 mm.
    Each matrix maps model positions in mm (homogeneous, model frame) to take positions in mm.
    """
    rng = np.random.default_rng([int(seed), 3])
    t = np.arange(int(frames)) / float(rate)

    def wander(amp):
        f = rng.uniform(0.05, 0.4, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        v = (np.sin(2 * np.pi * f[:, None] * t + ph[:, None]) / 3).sum(axis=0)
        return amp * (v - v[0])

    yaw, pitch, roll = wander(np.radians(5.0)), wander(np.radians(3.5)), wander(np.radians(2.0))
    move = np.stack([wander(10.0), wander(6.0), wander(10.0)], axis=1)
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(t), np.zeros_like(t)
    ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], axis=1).reshape(-1, 3, 3)
    rx = np.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], axis=1).reshape(-1, 3, 3)
    rz = np.stack([cr, -sr, zero, sr, cr, zero, zero, zero, one], axis=1).reshape(-1, 3, 3)
    rot = ry @ rx @ rz
    pivot = np.array([0.0, -100.0, -20.0])  # mm, top of the neck
    pose = np.zeros((len(t), 4, 4))
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = pivot - rot @ pivot + move
    pose[:, 3, 3] = 1.0
    return pose


def demo_take(bank: Bank, marker_map: MarkerMap, weights: np.ndarray, *, seed: int = 0,
              noise_mm: float = 0.3, occlusion: float = 0.01, rate: float = 60.0,
              head_pose: np.ndarray | None = None) -> Take:
    """The markers a tracker would report for ``weights``: positions in mm, noisy, with gaps.

    marker k at frame f = pose_f(10 * (p_k + sum_i weights[f, i] * xi_i(p_k))) + noise, where p_k is the
    marker's bound point on the neutral (cm) and xi_i(p_k) the expression deltas there.

    Parameters
    ----------
    bank : Bank
        Model units cm.
    marker_map : MarkerMap
        K markers; the take carries them all, in map order.
    weights : ndarray of shape (T, N)
        Expression weights per frame.
    seed : int
        Seeds the noise and the gaps.
    noise_mm : float
        Standard deviation of the white Gaussian noise on each coordinate, mm (0 for none).
    occlusion : float
        Fraction of marker samples lost, in gaps of 3-15 frames; frame 0 is always complete.
    rate : float
        Frames per second.
    head_pose : ndarray of shape (T, 4, 4), optional
        Rigid motion applied to the mm positions (see ``demo_head_pose``); None keeps the model frame.

    Returns
    -------
    Take with positions (T, K, 3), float32, units "mm".
    """
    if marker_map.units != "cm":
        raise FacebankError(f"{marker_map.source}: the demo take expects a map in cm, got {marker_map.units!r}")
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != bank.n_expressions or weights.shape[0] < 1:
        raise FacebankError(f"demo take: weights must have shape (T, {bank.n_expressions}), got {weights.shape}")
    if not (np.isfinite(noise_mm) and noise_mm >= 0):
        raise FacebankError(f"demo take: noise_mm must be >= 0, got {noise_mm}")
    if not 0.0 <= occlusion < 1.0:
        raise FacebankError(f"demo take: occlusion must be in [0, 1), got {occlusion}")
    frames = weights.shape[0]
    binding = marker_map.bind(bank)
    rest = binding.points(bank.neutral)  # (K, 3)
    at_markers = binding.points(bank.deltas)  # (N, K, 3)
    pos = 10.0 * (rest + np.einsum("tn,nkd->tkd", weights, at_markers))  # cm -> mm
    if head_pose is not None:
        head_pose = np.asarray(head_pose, dtype=np.float64)
        if head_pose.shape != (frames, 4, 4):
            raise FacebankError(f"demo take: head_pose must have shape ({frames}, 4, 4), got {head_pose.shape}")
        pos = np.einsum("tij,tkj->tki", head_pose[:, :3, :3], pos) + head_pose[:, None, :3, 3]
    rng = np.random.default_rng([int(seed), 2])
    if noise_mm > 0:
        pos = pos + rng.normal(0.0, noise_mm, pos.shape)
    k = pos.shape[1]
    if occlusion > 0 and frames > 1:
        # Gaps of 3..15 frames (mean 9): as many per marker as give the requested lost fraction.
        gaps = rng.poisson(occlusion * (frames - 1) / 9.0, k)
        for m in range(k):
            for _ in range(gaps[m]):
                length = int(rng.integers(3, 16))
                start = int(rng.integers(1, max(frames - length, 1) + 1))
                pos[start:start + length, m] = np.nan
    return Take(names=binding.names, positions=pos, rate=rate, units="mm",
                source=f"<demo take seed={seed}>")


def build_demo(*, seed: int = 0, frames: int = 600, noise_mm: float = 0.3, occlusion: float = 0.01,
               head_motion: bool = False, rate: float = 60.0) -> Demo:
    """The demo character, its marker map and a scripted take of ``frames`` frames at ``rate`` Hz.

    Deterministic by ``seed``. With ``head_motion`` the take also carries small rigid head motion
    (``Demo.head_pose``); without it the take stays in the model frame (converted to mm).
    """
    frames = int(frames)
    if frames < 1:
        raise FacebankError(f"demo: frames must be >= 1, got {frames}")
    bank = demo_bank()
    marker_map = demo_map(bank)
    weights = demo_script(bank.names, frames, rate, seed)
    pose = demo_head_pose(frames, rate, seed) if head_motion else None
    take = demo_take(bank, marker_map, weights, seed=seed, noise_mm=noise_mm, occlusion=occlusion,
                     rate=rate, head_pose=pose)
    weights.flags.writeable = False
    return Demo(bank=bank, marker_map=marker_map, take=take, true_weights=weights, head_pose=pose)
