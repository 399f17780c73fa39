"""How a bank's mesh is drawn: its polygons sorted into parts (skin, eyes, teeth, mouth, lashes), each
shaded apart, so the viewer and the contact sheet show eyeballs, teeth and a dark mouth, not one skin.

The parts are the bank's own: the material groups (``usemtl``) of the OBJ files it was loaded from,
their names sorted into kinds by keyword (ICT-FaceKit's twelve: face and back of head -> skin, sclera
and iris -> eye, teeth, gums and tongue -> mouth; its eyelashes, lacrimal fluid, eye blend and eye
occlusion are cards and films drawn through alpha textures the bank does not ship, so they are hidden).
A bank without groups (the demo) is all skin. An eye gets an iris and a pupil painted around its axis
(the cornea's bulge, else +z) and turns with the gaze weights (``rig.gaze.Gaze``) where the gaze shapes
leave the eyeball still, as ICT-FaceKit's do. The mouth and teeth darken with depth behind the lips.
Model convention: +y up, +z out of the face, +x the character's left. Colours are linear RGB in [0, 1].
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from .bank import Bank

if TYPE_CHECKING:
    from .rig.gaze import Gaze

__all__ = ["KINDS", "SHADING", "Eye", "Looks", "bank_looks", "part_kind"]

Kind = Literal["skin", "eye", "teeth", "mouth", "hidden"]
KINDS: tuple[Kind, ...] = ("skin", "eye", "teeth", "mouth", "hidden")

#: per kind: base colour (RGB), roughness (0 mirror .. 1 chalk) and specular strength, one table for
#: the viewer's materials and the contact sheet's shading
SHADING: dict[str, dict] = {
    "skin": {"color": (0.80, 0.62, 0.54), "roughness": 0.6, "specular": 0.12},
    "eye": {"color": (0.90, 0.89, 0.86), "roughness": 0.15, "specular": 0.6},
    "teeth": {"color": (0.86, 0.82, 0.72), "roughness": 0.35, "specular": 0.35},
    "mouth": {"color": (0.26, 0.06, 0.07), "roughness": 0.45, "specular": 0.15},
    "hidden": {"color": (0.0, 0.0, 0.0), "roughness": 1.0, "specular": 0.0},
}
_IRIS = np.array([0.30, 0.20, 0.13])      # a brown iris, its rim darker
_PUPIL = np.array([0.02, 0.02, 0.02])

#: the depth behind the front of the mouth (a share of its depth) at which it is darkest, and how dark
_CAVITY = (0.35, 0.1)

#: material-name keywords -> kind, first match wins (so "eyelash" is hidden before "eye" is an eye)
_KEYWORDS: tuple[tuple[tuple[str, ...], Kind], ...] = (
    (("lash", "occlusion", "blend", "lacrimal", "tear", "fluid", "shadow"), "hidden"),
    (("sclera", "iris", "pupil", "cornea", "eyeball", "eye"), "eye"),
    (("teeth", "tooth"), "teeth"),
    (("gum", "tongue", "mouth", "oral", "throat"), "mouth"),
)


def part_kind(name: str) -> Kind:
    """The kind a material name draws as: ``part_kind("M_ScleraLeft") == "eye"``; unknown names are skin."""
    low = name.lower()
    for words, kind in _KEYWORDS:
        if any(w in low for w in words):
            return kind
    return "skin"


@dataclass(frozen=True, eq=False)
class Eye:
    """One eyeball of the bank's mesh.

    Attributes
    ----------
    side : "left" or "right"
        The character's side (+x is left).
    vertices : ndarray of shape (P,), int64
        The eyeball's vertices (every eye part on that side: sclera, iris).
    centre : ndarray of shape (3,), float64
        Centre of the sphere fitted to its outer shell, model units, neutral.
    axis : ndarray of shape (3,), float64
        Unit direction it looks in at rest.
    iris_deg : float
        Angular radius of the iris about ``axis`` (the cornea's edge where the mesh has one).
    """

    side: Literal["left", "right"]
    vertices: np.ndarray
    centre: np.ndarray
    axis: np.ndarray
    iris_deg: float


@dataclass(frozen=True, eq=False)
class Looks:
    """The drawing of a bank: its parts, a colour per vertex, its eyes and how they turn.

    Attributes
    ----------
    parts : tuple of str, length P
        Part names (the OBJ's material names; ``("skin",)`` for a bank without groups).
    kinds : tuple of str, length P
        Each part's kind (``KINDS``).
    triangle_part : ndarray of shape (Ft,), int32
        The part of each of ``bank.triangles``.
    colors : ndarray of shape (V, 3), float32
        Base colour per vertex: its part's kind's colour, the eyes painted with iris and pupil, the
        mouth and teeth darker the deeper they lie.
    eyes : tuple of Eye
    gaze : rig.gaze.Gaze or None
        The eyes' rotations from the weights; None where the eyes do not turn (no gaze shapes, no eyes,
        or gaze shapes that move the eyeballs themselves).
    """

    parts: tuple[str, ...]
    kinds: tuple[str, ...]
    triangle_part: np.ndarray
    colors: np.ndarray
    eyes: tuple[Eye, ...] = ()
    gaze: "Gaze | None" = None

    @property
    def triangle_kind(self) -> np.ndarray:
        """(Ft,) int32: each triangle's index into ``KINDS``."""
        lut = np.array([KINDS.index(k) for k in self.kinds], np.int32)
        return lut[self.triangle_part]

    def eye_rotations(self, weights: np.ndarray) -> np.ndarray:
        """weights (..., N) -> (..., E, 3, 3) float64: each eye's rotation about its centre,
        R_y(yaw) R_x(-pitch); identities where the eyes do not turn."""
        w = np.asarray(weights, dtype=np.float64)
        lead = w.shape[:-1]
        if self.gaze is None:
            return np.broadcast_to(np.eye(3), lead + (len(self.eyes), 3, 3)).copy()
        r = self.gaze.rotations(w)                       # (..., 2, 3, 3): left, right
        return np.stack([r[..., 0 if e.side == "left" else 1, :, :] for e in self.eyes], axis=-3)

    def pose(self, positions: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """The rebuilt face (V, 3) at ``weights`` (N,) with its eyes turned: a new array, model units."""
        p = np.array(positions, dtype=np.float64)
        if self.gaze is None:
            return p
        for eye, r in zip(self.eyes, self.eye_rotations(weights)):
            p[eye.vertices] = (p[eye.vertices] - eye.centre) @ r.T + eye.centre
        return p

    def to_json(self) -> dict:
        """What the viewer page draws from: parts with their kind and shading, the triangles' parts as
        runs ``[part, count]`` over ``bank.triangles``, every vertex's colour (base64 of V x 3 uint8,
        linear), the eyes' vertices and pivots, and the gaze matrix."""
        tp = self.triangle_part
        cut = np.flatnonzero(np.diff(tp)) + 1
        starts = np.concatenate([[0], cut]) if len(tp) else np.zeros(0, np.int64)
        counts = np.diff(np.concatenate([starts, [len(tp)]])) if len(tp) else np.zeros(0, np.int64)
        return {
            "type": "looks",
            "parts": [{"name": n, "kind": k, **SHADING[k]} for n, k in zip(self.parts, self.kinds)],
            "runs": [[int(tp[s]), int(c)] for s, c in zip(starts, counts)],
            "colors": base64.b64encode(np.round(self.colors * 255).astype(np.uint8).tobytes()).decode(),
            "eyes": [{"side": e.side, "centre": e.centre.tolist(), "vertices": e.vertices.tolist()}
                     for e in self.eyes],
            # w @ gaze = [yaw, pitch] of the left eye, then the right, radians (rig.gaze's signs)
            "gaze": None if self.gaze is None else
            self.gaze.angles(np.eye(len(self.gaze.names))).reshape(len(self.gaze.names), 4).tolist(),
        }


def bank_looks(bank: Bank) -> Looks:
    """The looks of ``bank``: parts from the material groups of the OBJs it was loaded from
    (``bank.source`` a folder), else one skin part; eyes found and painted; gaze where it turns them."""
    names, face_part = _material_groups(bank)
    kinds = tuple(part_kind(n) for n in names) if len(names) > 1 else ("skin",)
    triangle_part = face_part[bank.tri_face].astype(np.int32)
    colors = np.empty((bank.n_vertices, 3), np.float32)
    colors[:] = SHADING["skin"]["color"]
    lut = np.array([SHADING[k]["color"] for k in kinds], np.float32)
    for i in range(len(kinds)):  # a vertex takes the colour of (one of) its triangles' parts
        colors[np.unique(bank.triangles[triangle_part == i])] = lut[i]
    eyes = _eyes(bank, triangle_part, kinds)
    for eye in eyes:
        colors[eye.vertices] = _paint_eye(bank.neutral[eye.vertices].astype(np.float64), eye)
    inside = [i for i, k in enumerate(kinds) if k in ("mouth", "teeth")]
    if inside:
        v = np.unique(bank.triangles[np.isin(triangle_part, inside)])
        z = bank.neutral[v, 2].astype(np.float64)
        front, span = np.percentile(z, 98), np.ptp(z)
        depth, darkest = _CAVITY
        f = np.clip(1.0 - (front - z) / max(depth * span, 1e-12), darkest, 1.0)
        colors[v] *= f[:, None].astype(np.float32)
    return Looks(parts=names, kinds=kinds, triangle_part=triangle_part, colors=colors, eyes=eyes,
                 gaze=_gaze(bank, eyes))


def _material_groups(bank: Bank) -> tuple[tuple[str, ...], np.ndarray]:
    """(part names, part per polygon (F,)) from an OBJ of the bank's source folder with the same polygons;
    one part "skin" otherwise. All OBJs of a bank folder share the topology, and an exporter writes the
    groups into all or none: a neutral-looking file is read first, then one other (not all 58 of a bank)."""
    plain = ("skin",), np.zeros(len(bank.face_sizes), np.int32)
    folder = Path(str(bank.source))
    if not folder.is_dir():
        return plain
    from .errors import FacebankError
    from .formats.obj import read_obj_materials

    files = sorted(folder.glob("*.obj"), key=lambda p: ("neutral" not in p.stem.lower(), p.name))
    for p in files[:2]:
        try:
            names, face_part = read_obj_materials(p)
        except FacebankError:
            continue
        if len(face_part) == len(bank.face_sizes) and len(names) > 1:
            return names, face_part
    return plain


def _sphere(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points (P, 3): centre (3,), radius."""
    a = np.c_[2.0 * x, np.ones(len(x))]
    c = np.linalg.lstsq(a, (x * x).sum(axis=1), rcond=None)[0]
    return c[:3], float(np.sqrt(max(c[3] + c[:3] @ c[:3], 0.0)))


def _eyes(bank: Bank, triangle_part: np.ndarray, kinds: tuple[str, ...]) -> tuple[Eye, ...]:
    eye_parts = [i for i, k in enumerate(kinds) if k == "eye"]
    if not eye_parts:
        return ()
    verts = np.unique(bank.triangles[np.isin(triangle_part, eye_parts)])
    p = bank.neutral.astype(np.float64)
    mid = 0.5 * (p[:, 0].min() + p[:, 0].max())
    out = []
    for side, sel in (("left", p[verts, 0] > mid), ("right", p[verts, 0] <= mid)):
        v = verts[sel]
        if len(v) < 8:
            continue
        x = p[v]
        c, _ = _sphere(x)
        r = np.linalg.norm(x - c, axis=1)
        c, rad = _sphere(x[r >= np.median(r)])       # the outer shell: an iris layer inside is not the ball
        d = x - c
        r = np.linalg.norm(d, axis=1)
        axis, iris = np.array([0.0, 0.0, 1.0]), 22.0
        bulge = r.max() - rad
        if bulge > 0.02 * rad:  # a cornea: the axis through its apex, the iris as wide as its front
            apex = d[r > rad + 0.7 * bulge].sum(axis=0)
            if apex[2] > 0:
                axis = apex / np.linalg.norm(apex)
                ang = np.degrees(np.arccos(np.clip(d @ axis / r, -1.0, 1.0)))
                cornea = (r > rad + 0.3 * bulge) & (ang < 45.0)
                iris = float(np.clip(ang[cornea].max(), 8.0, 40.0))
        out.append(Eye(side=side, vertices=v.astype(np.int64), centre=c, axis=axis, iris_deg=iris))
    return tuple(out)


def _paint_eye(x: np.ndarray, eye: Eye) -> np.ndarray:
    """Colours (P, 3) of an eyeball's vertices by their angle from its axis: pupil, iris, a darker rim,
    the white."""
    d = x - eye.centre
    ang = np.degrees(np.arccos(np.clip(d @ eye.axis / np.maximum(np.linalg.norm(d, axis=1), 1e-12), -1, 1)))
    t = ang / eye.iris_deg
    white = np.array(SHADING["eye"]["color"])
    col = np.where((t < 0.42)[:, None], _PUPIL, np.where((t < 0.8)[:, None], _IRIS,
                                                         np.where((t < 1.0)[:, None], 0.6 * _IRIS, white)))
    return col.astype(np.float32)


def _gaze(bank: Bank, eyes: tuple[Eye, ...]):
    """The ``Gaze`` of the bank's weights, when gaze shapes exist and leave the eyeballs where they are."""
    if not eyes:
        return None
    from .rig.gaze import Gaze

    gaze = Gaze(bank.names)
    if not gaze.driven:
        return None
    coef = gaze.angles(np.eye(bank.n_expressions)).reshape(bank.n_expressions, 4)
    movers = np.flatnonzero(np.abs(coef).sum(axis=1) > 0)
    verts = np.concatenate([e.vertices for e in eyes])
    size = float(np.ptp(bank.neutral[verts], axis=0).max())
    if np.abs(bank.deltas[movers][:, verts]).max(initial=0.0) > 0.01 * size:
        return None  # the shapes turn the eyeballs themselves
    return gaze
