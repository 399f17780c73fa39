"""The options of one solve run, typed and checked in one place.

Every face (the CLI, a character file, the library, replay, the viewer) describes *how* a take or a live
stream is solved with one ``SolveOptions``. It is validated once, in ``SolveOptions.__post_init__``, and
``FramePipeline`` either applies each field or refuses it with a message: no option is ever silently
ignored. A character file's ``[solve]`` and ``[filter]`` tables give a character's defaults
(``Character.options()``); ``SolveOptions.override`` lays a user's explicit choices over them.

``protocol(units)`` is the marker protocol every face uses by default on a real take (a bank and a map,
and the character files ``register`` and ``transfer`` write): each marker's density-peak neutral, a
6 Hz zero-phase low-pass (a Kalman filter live), the L1 prior and the smoothness scaled to the model's
units, six rigid nuisance columns. ``SolveOptions.plain()`` turns those back off (plain bounded least
squares on frame 0's neutral: ``--plain``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping, Sequence, get_args

from .errors import FacebankError

__all__ = ["SolveOptions", "WeightFilter", "Noise", "Method", "Hold", "protocol", "PROTOCOL_CM", "PROTOCOL_FIELDS"]

Method = Literal["auto", "normal", "lsq"]
Hold = Literal["last", "rest"]
CausalKind = Literal["none", "kalman", "one-euro"]
NeutralMethod = Literal["frame", "density"]

#: The marker protocol (issues 10 and 23) for a model in centimetres; ``protocol`` scales the lengths.
#:  - l1 = 0.03 cm^2: the MAP form of a Laplace prior on each weight, beta = 2 sigma^2 / b with sigma
#:    ~0.8 mm of per-coordinate misfit on real markers and b ~0.4 a shape's typical weight; it keeps
#:    opposite shapes (eyeBlink/eyeWide, jawOpen/mouthShrugLower) from switching on together to cancel;
#:  - rigid: six free rigid-motion columns absorb the head motion stabilisation leaves;
#:  - smoothness mu = 1 cm: a weight step of d costs like a marker d cm off, so it damps only
#:    single-frame flicker onto and off a bound;
#:  - lowpass_hz = 6: facial motion has little energy above 5 Hz, marker noise does (live: "kalman");
#:  - the density neutral, 3 mm kernel: frame 0 of a real take is rarely the rest face.
PROTOCOL_CM = {"neutral_method": "density", "neutral_bandwidth": 3.0, "lowpass_hz": 6.0, "causal": "kalman",
               "smoothness": 1.0, "l1": 0.03, "rigid": True}
#: the fields ``SolveOptions.plain`` resets to their plain values (the protocol's, and per-shape timing)
PROTOCOL_FIELDS = ("neutral_method", "lowpass_hz", "shape_hz", "causal", "causal_params", "smoothness", "l1",
                   "rigid")


@dataclass(frozen=True)
class WeightFilter:
    """A zero-phase post-filter of the weight curves (``facebank.filter.smooth_weights``).

    ``kind="gaussian"`` uses ``sigma`` (frames); ``kind="savgol"`` uses an odd ``window`` (frames) and
    ``order``. The result is clipped to the bounds.
    """

    kind: Literal["gaussian", "savgol"] = "gaussian"
    sigma: float = 2.0
    window: int = 9
    order: int = 3

    def __post_init__(self) -> None:
        if self.kind not in ("gaussian", "savgol"):
            raise FacebankError(f"weight filter: kind must be 'gaussian' or 'savgol', got {self.kind!r}")
        if not (_finite(self.sigma) and self.sigma > 0):
            raise FacebankError(f"weight filter: sigma must be a number > 0 (frames), got {self.sigma!r}")
        if not (_int(self.window) and self.window >= 3 and self.window % 2 == 1):
            raise FacebankError(f"weight filter: window must be an odd integer >= 3 (frames), got {self.window!r}")
        if not (_int(self.order) and 0 <= self.order < self.window):
            raise FacebankError(f"weight filter: order must be an integer in 0..{self.window - 1}, got {self.order!r}")

    @classmethod
    def parse(cls, text: str, where: str = "--post") -> "WeightFilter":
        """``gaussian[:SIGMA]`` or ``savgol[:WINDOW[,ORDER]]`` (the CLI spelling)."""
        kind, _, rest = str(text).partition(":")
        nums = [p for p in rest.split(",") if p.strip()] if rest else []
        try:
            if kind == "gaussian" and len(nums) <= 1:
                return cls("gaussian", sigma=float(nums[0]) if nums else 2.0)
            if kind == "savgol" and len(nums) <= 2:
                vals = [int(n) for n in nums]
                return cls("savgol", window=vals[0] if vals else 9, order=vals[1] if len(vals) > 1 else 3)
        except FacebankError as exc:  # before ValueError, its base
            raise FacebankError(f"{where}: {exc}") from None
        except ValueError:
            pass
        raise FacebankError(f"{where}: expected gaussian[:SIGMA] or savgol[:WINDOW[,ORDER]], got {text!r}")


#: the largest ``Noise.std``
NOISE_STD_MAX = 0.25


@dataclass(frozen=True)
class Noise:
    """Seeded noise re-introduced on the solved curves (``facebank.filter.add_noise``): ``std`` in weight
    units, band-limited at ``cutoff_hz`` when given, on ``shapes`` (names; all when empty)."""

    std: float = 0.02
    seed: int = 0
    cutoff_hz: float | None = None
    shapes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        # beyond a quarter of a weight's 0..1 span the noise, not the performance, is what moves the face
        if not (_finite(self.std) and 0 <= self.std <= NOISE_STD_MAX):
            raise FacebankError(f"noise: std must be a number in 0..{NOISE_STD_MAX:g} (weight units; 0.02 is "
                                f"typical), got {self.std!r}")
        if not (_int(self.seed) and self.seed >= 0):
            raise FacebankError(f"noise: seed must be an integer >= 0, got {self.seed!r}")
        if self.cutoff_hz is not None and not (_finite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise FacebankError(f"noise: cutoff_hz must be a number > 0, got {self.cutoff_hz!r}")


@dataclass(frozen=True)
class SolveOptions:
    """How a take (or a live stream) is solved.

    Attributes
    ----------
    neutral : int, Take or None
        The neutral face: a frame of the take, or a separate rest take (its first frame, or with
        "density" each marker's density peak from it), prepared like the take and, with head
        stabilisation, carried into the take's head frame on the stable markers. None (the default):
        frame 0, except that the "density" method on a registered map starts from the performer's
        registered rest face (see ``neutral_method``).
    neutral_method : {"frame", "density"}
        "frame" uses ``neutral`` as given; "density" moves each marker from a start to the nearest
        density peak of its (stabilised, filtered) trajectory (``facebank.neutral``): from the frame
        given, or by default from the map's registered rest face (``[registration] neutral``, carried
        onto this take's head frame on the stable markers) when there is one, else from frame 0. A take
        that begins mid-gesture then still finds its rest, which a frame-0 start misses.
    neutral_bandwidth : float, millimetres
        Kernel width of the "density" neutral.
    stabilise : tuple of str or None
        Rigid head markers; None uses the map's (or character's) ``[stabilise]``, () turns it off.
    lowpass_hz : float or None
        Zero-phase low-pass of the marker trajectories before the solve (offline).
    shape_hz : tuple of (str, float)
        Per-shape timing (a character's ``[filter.shapes]``): (expression name or glob, cutoff Hz)
        entries. Each marker is low-passed at the highest cutoff of the shapes that move it, each shape
        whose markers pass faster motion than it wants is smoothed at its own cutoff after the solve;
        shapes not listed get ``lowpass_hz``, which it needs. Live, the causal filter runs per marker at
        c_k / lowpass_hz times its speed and those weights through a causal low-pass
        (``facebank.timing``). Names and globs are checked against the solve's expressions by the pipeline.
    causal : {"none", "kalman", "one-euro"}, causal_params
        The live filter, with prediction across short gaps (``facebank.filter``).
    max_gap : int, frames a missing marker is bridged by the causal filter's prediction.
    smoothness : float
        mu of the per-frame term mu^2 ||w_t - w_{t-1}||^2.
    temporal : (mu1, mu2) or None
        Solve the whole take at once with first/second difference penalties (offline only).
    method : {"auto", "normal", "lsq"}
    l1 : float, (model units)^2
        The sparsity prior beta * sum |w_i| added to the objective (0: none).
    rigid : bool
        Six free rigid-motion columns absorb the head motion stabilisation left (the face uses w only).
    weight_filter : WeightFilter or None
        Zero-phase post-filter of the weight curves (offline).
    noise : Noise or None
        Seeded noise re-introduced after the post-filter (offline).
    min_coverage : float in [0, 1]
        A take must carry at least this share of the map's markers (and enough for the bank's
        identifiable shapes); ``allow_partial`` goes on anyway, with a warning.
    hold : {"last", "rest"}
        What a frame with no usable marker gives: the last solved pose, or the rest pose.
    """

    neutral: Any = None
    neutral_method: NeutralMethod = "frame"
    neutral_bandwidth: float = 3.0
    stabilise: tuple[str, ...] | None = None
    lowpass_hz: float | None = None
    shape_hz: tuple[tuple[str, float], ...] = ()
    causal: CausalKind = "none"
    causal_params: tuple[tuple[str, float], ...] = ()
    max_gap: int = 8
    smoothness: float = 0.0
    temporal: tuple[float, float] | None = None
    method: Method = "auto"
    l1: float = 0.0
    rigid: bool = False
    weight_filter: WeightFilter | None = None
    noise: Noise | None = None
    min_coverage: float = 0.5
    allow_partial: bool = False
    hold: Hold = "last"

    def __post_init__(self) -> None:
        from .take import Take

        if not (self.neutral is None or isinstance(self.neutral, Take) or _int(self.neutral)):
            raise FacebankError(f"options: neutral must be a frame number or a Take, got {self.neutral!r}")
        _choice(self.neutral_method, NeutralMethod, "neutral_method")
        if not (_finite(self.neutral_bandwidth) and self.neutral_bandwidth > 0):
            raise FacebankError(f"options: neutral_bandwidth must be > 0 mm, got {self.neutral_bandwidth!r}")
        if self.stabilise is not None:
            st = tuple(self.stabilise)
            if not all(isinstance(s, str) for s in st):
                raise FacebankError(f"options: stabilise must be marker names, got {self.stabilise!r}")
            if st and len(set(st)) < 3:
                raise FacebankError(f"options: stabilise needs at least 3 distinct rigid markers, got {list(st)}")
            object.__setattr__(self, "stabilise", st)
        if self.lowpass_hz is not None and not (_finite(self.lowpass_hz) and self.lowpass_hz > 0):
            raise FacebankError(f"options: lowpass_hz must be a number > 0, got {self.lowpass_hz!r}")
        self._check_shape_hz()
        _choice(self.causal, CausalKind, "causal")
        if not (_int(self.max_gap) and self.max_gap >= 0):
            raise FacebankError(f"options: max_gap must be an integer >= 0 (frames), got {self.max_gap!r}")
        if not (_finite(self.smoothness) and self.smoothness >= 0):
            raise FacebankError(f"options: smoothness must be a number >= 0, got {self.smoothness!r}")
        if self.temporal is not None:
            t = tuple(self.temporal)
            if len(t) != 2 or not all(_finite(x) and x >= 0 for x in t):
                raise FacebankError(f"options: temporal must be (mu1, mu2), two numbers >= 0, got {self.temporal!r}")
            object.__setattr__(self, "temporal", (float(t[0]), float(t[1])))
        _choice(self.method, Method, "method")
        if not (_finite(self.l1) and self.l1 >= 0):
            raise FacebankError(f"options: l1 must be a number >= 0 (model units squared), got {self.l1!r}")
        if not isinstance(self.rigid, bool):
            raise FacebankError(f"options: rigid must be true or false, got {self.rigid!r}")
        if self.weight_filter is not None and not isinstance(self.weight_filter, WeightFilter):
            raise FacebankError(f"options: weight_filter must be a WeightFilter, got {self.weight_filter!r}")
        if self.noise is not None and not isinstance(self.noise, Noise):
            raise FacebankError(f"options: noise must be a Noise, got {self.noise!r}")
        if not (_finite(self.min_coverage) and 0 <= self.min_coverage <= 1):
            raise FacebankError(f"options: min_coverage must be in [0, 1], got {self.min_coverage!r}")
        _choice(self.hold, Hold, "hold")

    def _check_shape_hz(self) -> None:
        table = self.shape_hz
        if isinstance(table, Mapping):
            table = tuple(table.items())
        try:
            pairs = tuple((p, h) for p, h in table)
        except (TypeError, ValueError):
            raise FacebankError(f"options: shape_hz must be (name or glob, Hz) pairs, got {self.shape_hz!r}") from None
        seen = set()
        for p, h in pairs:
            if not (isinstance(p, str) and p):
                raise FacebankError(f"options: shape_hz: a name or glob must be a non-empty string, got {p!r}")
            if p in seen:
                raise FacebankError(f'options: shape_hz: "{p}" is given twice')
            seen.add(p)
            if not (_finite(h) and h > 0):
                raise FacebankError(f'options: shape_hz."{p}": the cutoff must be a number > 0 (Hz), got {h!r}')
        if pairs and self.lowpass_hz is None:
            raise FacebankError("options: shape_hz needs lowpass_hz: the cutoff of the shapes not listed and "
                                "the live filter's reference speed")
        object.__setattr__(self, "shape_hz", tuple((p, float(h)) for p, h in pairs))

    def plain(self) -> "SolveOptions":
        """A copy without the protocol (``PROTOCOL_FIELDS`` at their plain values): the neutral as given
        (frame 0 by default), no low-pass or live filter, no smoothness, no L1 prior, no rigid columns."""
        plain = {f.name: f.default for f in dataclasses.fields(self) if f.name in PROTOCOL_FIELDS}
        return dataclasses.replace(self, **plain)

    def override(self, **changes: Any) -> "SolveOptions":
        """A copy with the given fields replaced; ``None`` values mean "not given" and keep the field."""
        unknown = [k for k in changes if k not in {f.name for f in dataclasses.fields(self)}]
        if unknown:
            raise FacebankError(f"options: unknown option {unknown[0]!r}")
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


def protocol(units: str = "cm", **overrides: Any) -> SolveOptions:
    """The marker protocol (``PROTOCOL_CM``) for a model in ``units``: the L1 prior (length^2) and the
    smoothness (length) scaled from centimetres; ``overrides`` replace fields (None keeps one)."""
    from .take import unit_scale

    s = unit_scale("cm", units, where="protocol: units")
    base = {**PROTOCOL_CM, "l1": PROTOCOL_CM["l1"] * s * s, "smoothness": PROTOCOL_CM["smoothness"] * s}
    return SolveOptions(**base).override(**overrides)


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) or (
        hasattr(x, "__index__") and not isinstance(x, bool) and not isinstance(x, float))


def _choice(value: Any, lit: Any, label: str) -> None:
    options: Sequence[str] = get_args(lit)
    if value not in options:
        raise FacebankError(f"options: {label} must be one of {', '.join(repr(o) for o in options)}, got {value!r}")
