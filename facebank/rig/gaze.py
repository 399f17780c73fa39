"""Eye rotations from the solved gaze weights, for receivers that turn eye bones (VMC's LeftEye/RightEye).

The gaze lives in the bank as blend shapes (ARKit's eyeLookIn/Out/Up/Down, ``_L``/``_R``); an avatar app
turns its own eye bones instead. ARKit's convention is read here: a gaze weight is the share of the eye's
range in that direction, so each direction has a maximum angle and

    yaw   = H (eyeLookOut_L - eyeLookIn_L)   left eye,  + toward the character's left
    yaw   = H (eyeLookIn_R  - eyeLookOut_R)  right eye, + toward the character's left
    pitch = U eyeLookUp - D eyeLookDown      each eye,  + up
    R     = R_y(yaw) R_x(-pitch)

in the bank's frame: +y up, +z out of the face, +x the character's left (right-handed; ICT-FaceKit's).
Defaults H = 30, U = 25, D = 20 degrees (the range ARKit-driven avatars use). These, not a bank's rigid
eyeball items, are what an eye bone gets: rigid items exist only on some characters (and ICT-FaceKit's
eyeballs do not turn with its eyeLook shapes), the weights are what every receiver also gets as blend
shapes. Float64 in, float64 out.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..errors import FacebankError

__all__ = ["Gaze", "GAZE_NAMES", "DEFAULT_ANGLES"]

#: the eight gaze shapes, ARKit spelling: per eye In, Out, Up, Down
GAZE_NAMES = tuple(f"eyeLook{d}{s}" for s in ("Left", "Right") for d in ("In", "Out", "Up", "Down"))
#: degrees: (horizontal, up, down)
DEFAULT_ANGLES = (30.0, 25.0, 20.0)


class Gaze:
    """Gaze weights -> each eye's yaw and pitch, or rotation.

    Parameters
    ----------
    names : sequence of N str
        The weights' names; the gaze shapes are found through the alias table (``eyeLookIn_L``,
        ``eyeLookInLeft``, ...). A direction no name drives contributes 0.
    horizontal, up, down : float, degrees
        The angle a weight of 1 turns the eye in that direction (> 0, < 90).
    """

    def __init__(self, names: Sequence[str], *, horizontal: float = DEFAULT_ANGLES[0],
                 up: float = DEFAULT_ANGLES[1], down: float = DEFAULT_ANGLES[2]) -> None:
        from ..names import alias_matrix

        for label, a in (("horizontal", horizontal), ("up", up), ("down", down)):
            if not (isinstance(a, (int, float)) and 0 < a < 90):
                raise FacebankError(f"gaze: the {label} angle must be in (0, 90) degrees, got {a!r}")
        self.names = tuple(names)
        self._m = alias_matrix(list(self.names), list(GAZE_NAMES))  # (8, N): each gaze shape's mean
        h, u, d = (math.radians(float(x)) for x in (horizontal, up, down))
        # (2 eyes, 2 angles) = coef (2, 2, 8) . gaze (8,)
        c = np.zeros((2, 2, 8))
        c[0, 0, 0:2] = (-h, h)    # left yaw: Out - In
        c[1, 0, 4:6] = (h, -h)    # right yaw: In - Out
        c[0, 1, 2:4] = (u, -d)
        c[1, 1, 6:8] = (u, -d)
        self._coef = c.reshape(4, 8) @ self._m  # (4, N)
        self.angles_deg = (float(horizontal), float(up), float(down))

    @property
    def driven(self) -> tuple[str, ...]:
        """The gaze shapes (ARKit names) some weight drives."""
        return tuple(n for n, row in zip(GAZE_NAMES, self._m) if row.any())

    def angles(self, weights: np.ndarray) -> np.ndarray:
        """weights (..., N) -> (..., 2, 2) float64: [left, right] x [yaw, pitch], radians (signs above)."""
        w = np.asarray(weights, dtype=np.float64)
        if w.shape[-1] != len(self.names):
            raise FacebankError(f"gaze: expected {len(self.names)} weights, got {w.shape[-1]}")
        return (w @ self._coef.T).reshape(w.shape[:-1] + (2, 2))

    def quaternions(self, weights: np.ndarray) -> np.ndarray:
        """One frame's weights (N,) -> (2, 4) float64: [left, right] unit quaternions x, y, z, w (w >= 0) of
        ``rotations``, for the live path (closed form, no matrix)."""
        (yl, pl), (yr, pr) = self.angles(weights).tolist()
        out = np.empty((2, 4))
        for i, (yaw, pitch) in enumerate(((yl, pl), (yr, pr))):
            # q_y(yaw) q_x(-pitch): (cy sx, sy cx, -sy sx, cy cx) with the half angles
            sy, cy = math.sin(yaw / 2), math.cos(yaw / 2)
            sx, cx = math.sin(-pitch / 2), math.cos(-pitch / 2)
            out[i] = cy * sx, sy * cx, -sy * sx, cy * cx
        return out

    def rotations(self, weights: np.ndarray) -> np.ndarray:
        """weights (..., N) -> (..., 2, 3, 3) float64: [left, right] eye rotations R_y(yaw) R_x(-pitch)."""
        a = self.angles(weights)
        yaw, pitch = a[..., 0], a[..., 1]
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        r = np.zeros(a.shape[:-1] + (3, 3))
        # R_y(yaw) @ R_x(-pitch), written out
        r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = cy, -sy * sp, sy * cp
        r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = 0.0, cp, sp
        r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = -sy, -cy * sp, cy * cp
        return r
