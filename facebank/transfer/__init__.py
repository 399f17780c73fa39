"""Expression transfer: give a new head mesh a full bank from a template bank.

Bank building, before anything is performed: ``transfer(template, target)`` finds where the target's
vertices lie on the template (``correspondence``: vertex to vertex for the same topology, else landmark
pairs + non-rigid registration), carries every template expression over by deformation transfer with
one factorisation for all of them (``deformation``), and returns a ``Bank`` on the target's topology
with the template's names, bounds and rest values. ``transfer_map`` carries a marker map over too, and
``write_transfer`` writes the OBJ-folder bank, an optional GLB and a character file.

Numbers: the transfer runs in float64 in the template's frame; the new bank stores float32 like every
bank. Positions and deltas are in the template's model units.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..bank import Bank, triangulate
from ..binding import MarkerMap
from ..errors import FacebankError
from ._geometry import TriangleLocator, triangle_normals
from .correspondence import Correspondence, Registration, correspond, register_nonrigid
from .deformation import (ContactPairs, RigidPart, TransferTiming, TriangleRepair, contact_pairs,
                          deformation_transfer, rigid_parts)

__all__ = ["transfer", "TransferResult", "transfer_map", "write_transfer", "read_pairs", "ict_landmarks",
           "triangle_quality", "Correspondence", "Registration", "RigidPart", "ContactPairs",
           "TransferTiming", "TriangleRepair", "correspond", "register_nonrigid"]


@dataclass(frozen=True, eq=False)
class TransferResult:
    """What ``transfer`` made.

    Attributes
    ----------
    bank : Bank
        The new bank: the target's neutral (Vt, 3) and topology, N transferred deltas (N, Vt, 3), float32.
    correspondence : Correspondence
    rigid : tuple of RigidPart
        Target parts moved rigidly.
    contacts : ContactPairs or None
        Pairs across openings whose open/closed state was kept.
    timing : TransferTiming
        Seconds of the transfer: setup, factorisation, contact patch, per-expression solves (the
        triangle repair included, and also given alone).
    repair : TriangleRepair or None
        Per expression, the target triangles flipped or collapsed by the solve where the template's are
        not, and how many of them the local repair left (``repair.success``: none); None when the
        repair did not run (``transfer(repair=...)``).
    correspondence_seconds : float
        Seconds finding the correspondence (similarity, registration, location on the template).
    analysis_seconds : float
        Seconds finding the rigid parts and the contact pairs in the template.
    """

    bank: Bank
    correspondence: Correspondence
    rigid: tuple[RigidPart, ...]
    contacts: ContactPairs | None
    timing: TransferTiming
    correspondence_seconds: float
    analysis_seconds: float = 0.0
    repair: TriangleRepair | None = None

    @property
    def total_seconds(self) -> float:
        t = self.timing
        return (self.correspondence_seconds + self.analysis_seconds + t.setup + t.factorisation + t.contacts
                + sum(t.per_expression))


def _target_mesh(target, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(positions (V, 3) float64, face_sizes, face_vertices, uvs) of a Bank, ObjMesh or (pos, sizes, verts)."""
    if isinstance(target, Bank):
        return target.neutral.astype(np.float64), target.face_sizes, target.face_vertices, target.uvs
    if hasattr(target, "vertices") and hasattr(target, "face_sizes"):
        return (np.asarray(target.vertices, np.float64), np.asarray(target.face_sizes),
                np.asarray(target.face_vertices), getattr(target, "uvs", None))
    try:
        pos, sizes, verts = target
    except (TypeError, ValueError):
        raise FacebankError(f"{where}: expected a Bank, an ObjMesh or (positions, face_sizes, face_vertices), "
                            f"got {type(target).__name__}") from None
    return np.asarray(pos, np.float64), np.asarray(sizes), np.asarray(verts), None


def transfer(template: Bank, target, *, pairs: np.ndarray | Sequence[Sequence[int]] | None = None,
             rigid: str | Sequence[Sequence[int]] = "auto", contacts: bool = True,
             region: np.ndarray | None = None, anchor: float = 0.1,
             registration: dict | None = None, repair: bool | None = None, collapse: float = 0.05,
             source: str | None = None, progress=None) -> TransferResult:
    """Carry every expression of ``template`` onto the ``target`` neutral.

    Parameters
    ----------
    template : Bank
        The template bank: neutral (Vs, 3), deltas (N, Vs, 3).
    target : Bank, ObjMesh or (positions (Vt, 3), face_sizes (F,), face_vertices (sum sizes,))
        The new head's neutral, in the template's units (any position, orientation and scale).
    pairs : array of shape (L, 2), int, optional
        (template vertex, target vertex) landmark pairs, L >= 4; needed when the topologies differ.
    rigid : "auto", "none", or a list of template vertex index lists
        Parts moved rigidly: "auto" finds the template's connected components that all expressions
        but a few move rigidly (ICT-FaceKit: eyeballs, teeth; ``deformation.rigid_parts``), and an
        expression that deforms such a part keeps the deformation; a list names them.
    contacts : bool
        Keep the template's open/closed state across eyelids and lips (see ``contact_pairs``).
    region : ndarray of shape (R,), int, optional
        Template vertices the registration may pull onto the target (default: all); the others follow.
    anchor : float
        Weight of the anchor term of ``deformation_transfer`` (dimensionless).
    registration : dict, optional
        Options of ``register_nonrigid`` (stiffness schedule, iterations...).
    repair : bool, optional
        Re-solve, locally, the target triangles that an expression flips (normal turned past 90
        degrees) or collapses (area below ``collapse`` x the neutral's) where the template's own
        expression does not; ``TransferResult.repair`` says what was done. Default (None): on for a
        target of the template's topology, off for another one, where a remesher's slivers make it
        slow (ICT onto a decimated 26k head: ~500 triangles an expression, ~3 s each) and it is judged
        against the template triangles near each target triangle rather than its own one; pass True
        to have it there too.
    collapse : float
        The area fraction, in (0, 1), below which a triangle counts as collapsed.
    """
    where = source or "transfer"
    y, sizes, fverts, uvs = _target_mesh(target, where)
    if y.ndim != 2 or y.shape[1] != 3 or len(y) < 3:
        raise FacebankError(f"{where}: target positions must have shape (V, 3), got {y.shape}")
    if not np.isfinite(y).all():
        raise FacebankError(f"{where}: target has non-finite positions")
    ttris, _ = triangulate(sizes, fverts)
    if len(ttris) == 0:
        raise FacebankError(f"{where}: target has no faces")
    if not 0.0 < collapse < 1.0:
        raise FacebankError(f"{where}: collapse must be an area fraction in (0, 1), got {collapse!r}")
    if not isinstance(rigid, str) and rigid is not None:
        rigid_list = [np.asarray(r, dtype=np.int64) for r in rigid]
        for i, r in enumerate(rigid_list):
            if r.size == 0 or r.min() < 0 or r.max() >= template.n_vertices:
                raise FacebankError(f"{where}: rigid part {i} has a vertex outside 0..{template.n_vertices - 1}")
    elif rigid not in ("auto", "none"):
        raise FacebankError(f"{where}: rigid must be 'auto', 'none' or a list of vertex lists, got {rigid!r}")
    x = template.neutral.astype(np.float64)
    xi = template.deltas.astype(np.float64)
    stris = template.triangles
    same = len(y) == len(x) and np.array_equal(ttris, stris)
    pr = None
    if pairs is not None:
        pr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        bad_s = (pr[:, 0] < 0) | (pr[:, 0] >= len(x))
        bad_t = (pr[:, 1] < 0) | (pr[:, 1] >= len(y))
        if bad_s.any():
            raise FacebankError(f"{where}: pair {int(np.argmax(bad_s))}: template vertex {int(pr[bad_s][0, 0])} "
                                f"is outside 0..{len(x) - 1}")
        if bad_t.any():
            raise FacebankError(f"{where}: pair {int(np.argmax(bad_t))}: target vertex {int(pr[bad_t][0, 1])} "
                                f"is outside 0..{len(y) - 1}")
    if not same and (pr is None or len(pr) < 4):
        raise FacebankError(f"{where}: the target's topology differs from the template's "
                            f"({len(y)} vs {len(x)} vertices); give at least 4 landmark pairs "
                            f"(got {0 if pr is None else len(pr)})")
    t0 = time.perf_counter()
    reg_opts = dict(registration or {})
    corr = correspond(x, stris, y, ttris, pairs=pr, registration=reg_opts,
                      region=None if region is None else np.asarray(region, dtype=np.int64))
    t_corr = time.perf_counter() - t0
    t0 = time.perf_counter()
    if rigid == "auto":
        parts = rigid_parts(x, stris, xi, corr, ttris)
    elif rigid == "none" or rigid is None:
        parts = []
    else:
        parts = _named_rigid(rigid_list, corr, ttris)
    cps = None
    if contacts:
        excl = np.concatenate([p.template for p in parts]) if parts else None
        cps = contact_pairs(x, stris, xi, corr, exclude=excl)
    t_analysis = time.perf_counter() - t0
    do_repair = corr.same_topology if repair is None else bool(repair)
    d_al, timing, rep = deformation_transfer(x, stris, xi, corr, ttris, rigid=parts, contacts=cps, anchor=anchor,
                                             repair=do_repair, collapse=collapse, progress=progress)
    deltas = corr.to_target_frame(d_al)
    bank = Bank(names=template.names, neutral=y, deltas=deltas, face_sizes=sizes, face_vertices=fverts,
                lo=template.lo, hi=template.hi, rest=template.rest, uvs=uvs,
                source=source or f"transfer of {template.source}")
    return TransferResult(bank=bank, correspondence=corr, rigid=tuple(parts), contacts=cps, timing=timing,
                          correspondence_seconds=t_corr, analysis_seconds=t_analysis,
                          repair=rep if do_repair else None)


def _named_rigid(parts: list[np.ndarray], corr: Correspondence, ttris: np.ndarray) -> list[RigidPart]:
    """Template vertex lists -> rigid parts: the target vertices whose point lies on that template part."""
    dominant = np.asarray(corr.vertex_map.argmax(axis=1)).ravel()
    out = []
    for p in parts:
        member = np.zeros(corr.vertex_map.shape[1], bool)
        member[p] = True
        tv = np.nonzero(member[dominant])[0]
        if len(tv):
            out.append(RigidPart(target=tv, template=np.asarray(p)))
    return out


def triangle_quality(bank: Bank, *, region: np.ndarray | None = None, collapse: float = 0.05,
                     reference: Bank | None = None) -> dict:
    """Flipped and collapsed triangles of every expression against the neutral.

    A triangle is flipped when its normal turns by more than 90 degrees, collapsed when its area falls
    below ``collapse`` x its neutral area. ``region`` (R,) restricts to triangles with all corners in it.
    With ``reference`` (a bank of the same topology and names, e.g. the template) only the triangles
    that are fine in the reference's same expression are counted: the flips transfer added.
    Returns {"flipped": (N,) int, "collapsed": (N,) int, "triangles": int}.
    """
    x = bank.neutral.astype(np.float64)
    tris = bank.triangles
    if region is not None:
        m = np.zeros(len(x), bool)
        m[region] = True
        tris = tris[m[tris].all(axis=1)]
    n0 = triangle_normals(x, tris, unit=False)
    a0 = np.linalg.norm(n0, axis=1)
    ok = a0 > 0
    flipped = np.zeros(bank.n_expressions, int)
    collapsed = np.zeros(bank.n_expressions, int)

    def bad(pos, e, n_rest, a_rest):
        n1 = triangle_normals(pos + bank_or_ref[e], tris, unit=False)
        a1 = np.linalg.norm(n1, axis=1)
        return (np.einsum("ij,ij->i", n_rest, n1) < 0) & ok, (a1 < collapse * a_rest) & ok

    if reference is not None:
        xr = reference.neutral.astype(np.float64)
        nr = triangle_normals(xr, tris, unit=False)
        ar = np.linalg.norm(nr, axis=1)
    for e in range(bank.n_expressions):
        bank_or_ref = bank.deltas
        f, c = bad(x, e, n0, a0)
        if reference is not None:
            bank_or_ref = reference.deltas
            fr, cr = bad(xr, reference.index(bank.names[e]), nr, ar)
            f, c = f & ~fr, c & ~cr
        flipped[e] = int(f.sum())
        collapsed[e] = int(c.sum())
    return {"flipped": flipped, "collapsed": collapsed, "triangles": int(ok.sum())}


def read_pairs(path: str | os.PathLike) -> np.ndarray:
    """A pairs file (TOML): ``pairs = [[template_vertex, target_vertex], ...]``, or ``template = [...]``
    and ``target = [...]`` of the same length. Returns (L, 2) int64. (``target = [...]`` alone, for a
    template with ICT-FaceKit's ``vertex_indices.json`` landmarks, is resolved by ``facebank transfer``.)"""
    from ..formats.maptoml import read_toml

    path = Path(path)
    data = read_toml(path)
    if "pairs" in data:
        arr = data["pairs"]
        if not isinstance(arr, list) or not all(isinstance(p, list) and len(p) == 2 for p in arr):
            raise FacebankError(f"{path}: pairs: expected a list of [template_vertex, target_vertex], got {arr!r:.60}")
        try:
            out = np.array(arr, dtype=np.int64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise FacebankError(f"{path}: pairs: vertex indices must be integers") from None
        return out
    if "target" not in data or "template" not in data:
        raise FacebankError(f"{path}: expected pairs = [[template, target], ...] or template = [...] and "
                            f"target = [...], found keys {sorted(data)}")
    tmpl, tgt = data["template"], data["target"]
    if isinstance(tmpl, str):
        raise FacebankError(f"{path}: template: expected a list of template vertices, got {tmpl!r} "
                            f"(named landmark sets are resolved by the command line: --template-landmarks)")
    if not isinstance(tmpl, list) or not isinstance(tgt, list) or len(tmpl) != len(tgt):
        raise FacebankError(f"{path}: template and target must be lists of the same length "
                            f"(got {len(tmpl) if isinstance(tmpl, list) else tmpl!r} and "
                            f"{len(tgt) if isinstance(tgt, list) else tgt!r})")
    try:
        return np.stack([np.array(tmpl, dtype=np.int64), np.array(tgt, dtype=np.int64)], axis=1)
    except (TypeError, ValueError):
        raise FacebankError(f"{path}: template and target must hold integer vertex indices") from None


def ict_landmarks(bank_folder: str | os.PathLike) -> np.ndarray | None:
    """ICT-FaceKit's 68 landmark vertices (``vertex_indices.json`` beside the OBJs), or None."""
    p = Path(bank_folder) / "vertex_indices.json"
    if not p.is_file():
        return None
    try:
        return np.asarray(json.loads(p.read_text())["idx_to_landmark_verts"], dtype=np.int64)
    except (KeyError, ValueError, TypeError):
        raise FacebankError(f"{p}: expected idx_to_landmark_verts, a list of vertex indices") from None


def transfer_map(marker_map: MarkerMap, template: Bank, result: TransferResult) -> MarkerMap:
    """The template's marker map bound onto the new bank: each marker's template point (vertex or
    triangle + barycentric) is located on the target surface and written as triangle + barycentric
    (a vertex where the topology is the same). A ``[registration]`` table is composed with the
    template -> target similarity."""
    corr = result.correspondence
    new_bank = result.bank
    binding = marker_map.bind(template)
    entries = {m.name: m for m in marker_map.markers}
    if corr.same_topology:
        out = list(marker_map.markers)
    else:
        fitted = corr.registration.positions
        pts = np.einsum("kj,kjd->kd", binding.barycentric, fitted[binding.triangles])
        loc = TriangleLocator(corr.aligned, new_bank.triangles)
        tri, bary, _ = loc.query(pts)
        out = []
        for k, name in enumerate(binding.names):
            m = entries[name]
            b = np.clip(bary[k], 0.0, 1.0)
            b = b / b.sum()
            out.append(dataclasses.replace(m, vertex=None, face=None,
                                           triangle=tuple(int(v) for v in new_bank.triangles[tri[k]]),
                                           barycentric=tuple(float(v) for v in b)))
    extra = dict(marker_map.extra)
    reg = extra.get("registration")
    if isinstance(reg, dict) and (corr.scale != 1.0 or not np.allclose(corr.rotation, np.eye(3))
                                  or np.any(corr.translation)):
        s, r, t = corr.scale, corr.rotation, corr.translation
        reg = dict(reg)
        if "linear" in reg:
            reg["linear"] = (s * r @ np.asarray(reg["linear"], float)).tolist()
        if "rotation" in reg:
            reg["rotation"] = (r @ np.asarray(reg["rotation"], float)).tolist()
        if "scale" in reg:
            reg["scale"] = float(reg["scale"]) * s
        if "translation" in reg:
            reg["translation"] = (s * r @ np.asarray(reg["translation"], float) + t).tolist()
        extra["registration"] = reg
    return MarkerMap(markers=tuple(out), units=marker_map.units, source=f"{marker_map.source} -> transfer",
                     extra=extra)


def write_transfer(result: TransferResult, out: str | os.PathLike, *, marker_map: MarkerMap | None = None,
                   neutral: str = "neutral", glb: bool = False, name: str | None = None,
                   units: str = "cm", leave_out: Sequence[str] = (), template: str | None = None,
                   tables: Mapping[str, Mapping] | None = None) -> dict[str, Path]:
    """Write the new bank as a folder of OBJs (``<neutral>.obj`` + one per expression), a character
    file ``<name>.toml`` binding ``marker_map`` (when given) onto it with ``tables`` (a template
    character's ``[bounds]``/``[filter]``/``[solve]``/``[neutral]``, ``character.template_tables``), and
    optionally ``<name>.glb``. Returns the written paths by kind."""
    from ..character.write import table_lines
    from ..formats.obj import write_obj
    from ..formats.maptoml import _fmt, _key, map_to_dict

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bank = result.bank
    name = name or out.name
    paths: dict[str, Path] = {}
    paths["neutral"] = write_obj(out / f"{neutral}.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(out / f"{n}.obj", bank.neutral.astype(np.float64) + bank.deltas[i], bank.face_sizes,
                  bank.face_vertices)
    paths["bank"] = out
    lines = [f"# made by facebank transfer: the expressions of {template or 'a template bank'} on {result.bank.source}",
             f"name = {_fmt(name)}", f"units = {_fmt(marker_map.units if marker_map else units)}"]
    if marker_map is not None and marker_map.extra:
        # registration / stabilise / calibration tables live in a map file, which the character names
        paths["map"] = _write_map_file(out / f"{name}-map.toml", marker_map)
        lines.append(f"map = {_fmt(paths['map'].name)}")
    lines += ["", "[bank]", 'source = "."', f"neutral = {_fmt(neutral)}"]
    if leave_out:
        lines.append(f"leave_out = {_fmt(list(leave_out))}")
    lines += table_lines(tables, str(out / f"{name}.toml"))
    if marker_map is not None and not marker_map.extra:
        for mname, body in map_to_dict(marker_map)["markers"].items():
            lines.append(f"\n[markers.{_key(mname)}]")
            lines += [f"{k} = {_fmt(v)}" for k, v in body.items()]
    paths["character"] = out / f"{name}.toml"
    paths["character"].write_text("\n".join(lines) + "\n")
    if glb:
        from ..formats.gltf import write_gltf

        paths["glb"] = write_gltf(out / f"{name}.glb", bank, name=name, units=units)
    return paths


def _write_map_file(path: Path, marker_map: MarkerMap) -> Path:
    from ..formats.maptoml import write_map

    return write_map(path, marker_map, header="marker map carried onto the transferred bank by facebank transfer")
