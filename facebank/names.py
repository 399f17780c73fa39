"""The alias table: ARKit's 52 blendshape names and the ``_L``/``_R`` spelling, in one place.

Every exporter, importer and live input (Live Link Face, Face Cap) renames expressions through this
module, so a character whose bank says ``eyeBlink_L`` is driven by a stream saying ``EyeBlinkLeft``.

Canonical channels
------------------
Names are compared through *canonical channels*: the ``_L``/``_R`` spelling of ICT-FaceKit
(``eyeBlink_L``, ``jawOpen``), matched case-insensitively, with the suffixes ``Left``/``Right``,
``_L``/``_R``, ``_Left``/``_Right``, ``.L``/``.R`` all meaning a side. ARKit has two one-sided shapes
that ICT-FaceKit splits per side, ``browInnerUp`` and ``cheekPuff``:

* importing (ARKit -> ``_L/_R``): ARKit ``browInnerUp`` drives both ``browInnerUp_L`` and
  ``browInnerUp_R`` with its own value;
* exporting (``_L/_R`` -> ARKit): ARKit ``browInnerUp`` is the mean of ``browInnerUp_L`` and
  ``browInnerUp_R`` (a side absent from the source counts as 0).

"Left" means the same side in both spellings (the performer's left, as ARKit and ICT-FaceKit both
define it); this is a renaming, never a mirror. Names outside the table (``cheekRaiser_L``,
``PupilDilate_R``, a character's own shapes) pass through unchanged: they map only onto the same name.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np

from .errors import FacebankError, did_you_mean

__all__ = ["arkit_names", "to_arkit", "arkit_send_names", "merge_matrix", "from_arkit", "canonical", "alias_matrix", "map_weights",
           "unmapped", "conform_weights"]

# Apple's order (ARFaceAnchor.BlendShapeLocation as listed by ARKit and Unreal's EARFaceBlendShape,
# the order Live Link Face streams).
_ARKIT = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)
assert len(_ARKIT) == 52 and len(set(_ARKIT)) == 52

# ARKit shapes without a side whose _L/_R rigs split them per side.
_SPLIT = ("browInnerUp", "cheekPuff")

# jawLeft/mouthRight are directions, not sides: they keep their name in the _L/_R spelling.
_DIRECTIONAL = {"jawLeft", "jawRight", "mouthLeft", "mouthRight"}

_SIDE = re.compile(r"^(?P<base>.+?)(?:_left|_right|left|right|_l|_r|\.l|\.r)$", re.IGNORECASE)


def _lr(arkit: str) -> str:
    """ARKit spelling -> _L/_R spelling of one name."""
    if arkit in _DIRECTIONAL:
        return arkit
    for word, tag in (("Left", "_L"), ("Right", "_R")):
        if arkit.endswith(word):
            return arkit[: -len(word)] + tag
    return arkit


# lower-cased key -> canonical channel(s) it drives; built once from the ARKit list.
_DRIVES: dict[str, tuple[str, ...]] = {}
_TO_ARKIT: dict[str, str] = {}  # canonical channel (lower) -> ARKit name
for _a in _ARKIT:
    if _a in _SPLIT:
        _DRIVES[_a.lower()] = (f"{_a}_L", f"{_a}_R")
        for _c in (f"{_a}_L", f"{_a}_R"):
            _DRIVES[_c.lower()] = (_c,)
            _TO_ARKIT[_c.lower()] = _a
    else:
        _DRIVES[_a.lower()] = (_lr(_a),)
        _DRIVES[_lr(_a).lower()] = (_lr(_a),)
        _TO_ARKIT[_lr(_a).lower()] = _a


def _key(name: str) -> str:
    """Lower-cased name with its side suffix spelled ``_l``/``_r``, for lookups."""
    low = name.strip().lower()
    if low in _DRIVES:
        return low
    m = _SIDE.match(low)
    if m:
        side = "_l" if low[len(m["base"]):].lstrip("_.").startswith("l") else "_r"
        cand = m["base"] + side
        if cand in _DRIVES:
            return cand
    return low


def arkit_names() -> tuple[str, ...]:
    """The 52 ARKit blendshape names in Apple's order."""
    return _ARKIT


def canonical(name: str) -> tuple[str, ...]:
    """The canonical channels a name drives: ``("eyeBlink_L",)`` for ``EyeBlinkLeft``,
    ``("browInnerUp_L", "browInnerUp_R")`` for ARKit ``browInnerUp``, ``(name,)`` for a name outside
    the table."""
    return _DRIVES.get(_key(name), (name,))


def to_arkit(name: str) -> str | None:
    """The ARKit name for ``name`` (either spelling, any case), or None when ARKit has no such shape.

    ``eyeBlink_L`` -> ``eyeBlinkLeft``; ``browInnerUp_L`` -> ``browInnerUp`` (a one-sided ARKit shape:
    on export it is the mean of both sides, see ``alias_matrix``); ``cheekRaiser_L`` -> None.
    """
    chans = _DRIVES.get(_key(name))
    return None if chans is None else _TO_ARKIT[chans[0].lower()]


def from_arkit(name: str) -> str:
    """The ``_L``/``_R`` spelling of an ARKit name: ``eyeBlinkLeft`` -> ``eyeBlink_L``.

    The one-sided shapes keep their name (``browInnerUp``); ``alias_matrix`` makes them drive both
    ``browInnerUp_L`` and ``browInnerUp_R`` when the destination splits them. Raises FacebankError
    for a name that is not one of the 52.
    """
    key = _key(name)
    for a in _ARKIT:
        if a.lower() == key:
            return _lr(a)
    if len(_DRIVES.get(key, ())) == 1:  # already the _L/_R spelling of a table name
        return _DRIVES[key][0]
    raise FacebankError(f"blendshape name {name!r}: expected one of the 52 ARKit names"
                        f"{did_you_mean(name, _ARKIT, n=3)}")


def alias_matrix(src_names: Sequence[str], dst_names: Sequence[str]) -> np.ndarray:
    """The linear map from weights named ``src_names`` to weights named ``dst_names``.

    Returns
    -------
    M : ndarray of shape (Nd, Ns), float64
        ``w_dst = M @ w_src``. Each source name is expanded into its canonical channels (ARKit
        ``browInnerUp`` drives ``browInnerUp_L`` and ``_R``); each destination name reads the mean of
        its channels (ARKit ``browInnerUp`` = mean of both sides). A destination name no source
        drives gets a zero row; a source name no destination reads gets a zero column (see
        ``unmapped``). Built once per stream and applied per frame, so the live path never looks a
        name up twice.
    """
    src = list(src_names)
    dst = list(dst_names)
    col: dict[str, list[int]] = {}
    for j, s in enumerate(src):
        for c in canonical(s):
            col.setdefault(c.lower(), []).append(j)
    m = np.zeros((len(dst), len(src)))
    for i, d in enumerate(dst):
        chans = canonical(d)
        for c in chans:
            for j in col.get(c.lower(), ()):
                m[i, j] += 1.0 / len(chans)
    return m


def unmapped(src_names: Sequence[str], dst_names: Sequence[str]) -> tuple[str, ...]:
    """Source names that no destination name reads (their weights are dropped by ``map_weights``)."""
    m = alias_matrix(src_names, dst_names)
    return tuple(s for j, s in enumerate(src_names) if not m[:, j].any())


def map_weights(src_names: Sequence[str], weights: np.ndarray, dst_names: Sequence[str]) -> np.ndarray:
    """Rename weights through the alias table.

    Parameters
    ----------
    src_names : sequence of str, length Ns
    weights : ndarray of shape (..., Ns)
    dst_names : sequence of str, length Nd

    Returns
    -------
    ndarray of shape (..., Nd), the dtype of ``weights`` (float64 for integer input).
    """
    w = np.asarray(weights)
    if w.shape[-1:] != (len(src_names),):
        raise FacebankError(f"weights: last axis must have {len(src_names)} entries (one per name), "
                            f"got shape {w.shape}")
    dtype = w.dtype if np.issubdtype(w.dtype, np.floating) else np.float64
    m = alias_matrix(src_names, dst_names).astype(dtype)
    return w.astype(dtype, copy=False) @ m.T


def conform_weights(src_names: Sequence[str], weights: np.ndarray, dst_names: Sequence[str]
                    ) -> tuple[np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """Weights named ``src_names`` (a file, a stream) onto a bank's ``dst_names``.

    Returns ``(weights (..., Nd), dropped, undriven)``: the mapped weights, the source names no bank
    expression reads, and the bank expressions no source name drives (held at 0). Identical name lists
    pass through without a matrix product.
    """
    w = np.asarray(weights, dtype=np.float64)
    if tuple(src_names) == tuple(dst_names):
        return w, (), ()
    m = alias_matrix(src_names, dst_names)
    dropped = tuple(s for j, s in enumerate(src_names) if not m[:, j].any())
    undriven = tuple(d for i, d in enumerate(dst_names) if not m[i].any())
    return map_weights(src_names, w, dst_names), dropped, undriven


def arkit_send_names(names: Sequence[str], *, keep_other: bool = False) -> tuple[tuple[str | None, ...], tuple[str, ...]]:
    """What a receiver of ARKit names gets for each of ``names``: its ARKit name, or for a name outside
    the table (``cheekRaiser_L``, ``PupilDilate_R``) None — not sent — or, with ``keep_other``, its own name.

    Returns ``(per-name send names, left out)``. Several names can share one ARKit name (``browInnerUp_L``
    and ``_R``): ``merge_matrix`` combines them.
    """
    out, lost = [], []
    for n in names:
        a = to_arkit(n)
        if a is None:
            lost.append(n)
            out.append(n if keep_other else None)
        else:
            out.append(a)
    return tuple(out), (() if keep_other else tuple(lost))


def merge_matrix(names: Sequence[str | None]) -> tuple[tuple[str, ...], np.ndarray]:
    """One value per distinct name: the rule every ARKit output follows.

    Parameters
    ----------
    names : sequence of N str or None
        The name each input weight is sent under (None: not sent); a name may repeat.

    Returns
    -------
    out : tuple of Nd distinct names, in first-appearance order
    M : ndarray of shape (Nd, N), float64
        ``v = M @ w``. A name's value is the mean of its ``c`` channels, ``c`` = max(its canonical channel
        count, the inputs sent under it): ARKit ``browInnerUp`` = (browInnerUp_L + browInnerUp_R) / 2
        — and half of one side when the bank has only that side, as in the weights files
        (``alias_matrix``) — and two inputs under one plain name give their mean. Never the last one
        sent: a receiver keeps one value per name.
    """
    order: list[str] = []
    cols: dict[str, list[int]] = {}
    for j, n in enumerate(names):
        if n is None:
            continue
        if n not in cols:
            order.append(n)
            cols[n] = []
        cols[n].append(j)
    m = np.zeros((len(order), len(names)))
    for i, n in enumerate(order):
        c = max(len(canonical(n)), len(cols[n]))
        m[i, cols[n]] = 1.0 / c
    return tuple(order), m
