"""A character file: one TOML file holds everything that makes a bank into a performable character.

The bank source, the marker map, per-expression bounds and rest values, expressions left out, splits,
sub-banks, virtual markers, accessories, eyelids, filters and stabilisation markers. ``load_character``
reads and validates the file once — every error names the file and the key path, with expected vs
found, e.g. ``hero.toml: accessories.teeth.drivers[2]: unknown expression "smlie" (did you mean
"smile"?)`` — and returns a frozen ``Character``. Relative paths are resolved against the file's folder.

Schema (every table but the bank and the markers is optional)::

    name = "hero"                       # default: the file's stem
    units = "cm"                        # model units, for an inline map
    map = "hero-map.toml"               # a marker map file ... or inline [markers.NAME] tables below

    [bank]
    source = "../data/ict-facekit"      # folder of OBJs (one expression a file) or a .glb/.gltf
    neutral = "generic_neutral_mesh"    # the neutral's file stem (OBJ folders; default "neutral")
    # mesh = ["Head", "Teeth"]          # glTF/VRM avatars: the meshes to read (default: all that share
                                        #   target names with the main one, joined into one bank)
    leave_out = ["PupilDilate_L", "PupilDilate_R"]   # expressions dropped from the character

    [markers.Chin]                      # inline map: the same schema as a map file
    vertex = 1234
    weight = 1.0
    [markers.MouthCorner_L]
    triangle = [10, 11, 12]
    barycentric = [0.2, 0.3, 0.5]

    [bounds]                            # per expression (a split one's name covers both halves)
    jawOpen = { hi = 0.9 }
    mouthPucker_L = { lo = 0.0, hi = 1.0, rest = 0.0 }

    [split]                             # one shape -> X_L + X_R, summing exactly to X
    expressions = ["mouthPucker"]
    unsplittable = ["jawOpen"]          # asking to split one of these is an error
    width = 1.0                         # blend band across the plane, model units
    plane = { point = [0, 0, 0], normal = [1, 0, 0] }  # default: the neutral's symmetry plane; the
                                        # normal points to the _L side (the character's left)

    [solve]
    dims = 3                            # 3, or 2 (x and y only)
    method = "auto"                     # "auto" | "normal" | "lsq"
    smoothness = 0.0                    # per-frame temporal term mu
    temporal = [0.0, 1.0]               # or the whole take at once: first/second difference penalties
    l1 = 0.03                           # sparsity prior beta * sum |w|, model units squared
    rigid = true                        # free rigid-motion columns absorb head motion left over
    hold = "last"                       # a frame with no marker: "last" pose or "rest"
    min_coverage = 0.5                  # share of the map's markers a take must carry

    [neutral]                           # which face is the neutral
    method = "frame"                    # "frame" | "density" (each marker's density peak near it)
    frame = 0
    bandwidth_mm = 3.0

    [filter]                            # stored and checked here; the pipeline applies it
    lowpass_hz = 8.0                    # offline zero-phase low-pass (none when absent)
    causal = "one-euro"                 # live: "one-euro" | "kalman" | "none"
    min_cutoff = 1.0                    # one-euro parameters (Hz, -, Hz)
    beta = 0.007
    d_cutoff = 1.0
    max_gap = 10                        # frames bridged by prediction
    # accel_std, noise_std              # kalman parameters
    weights = "gaussian"                # post-filter of the weight curves: "gaussian" (sigma, frames)
    sigma = 2.0                         #   or "savgol" (window, order)
    noise = { std = 0.01, seed = 1 }    # seeded noise re-introduced on the curves (cutoff_hz, shapes)
    [filter.shapes]                     # per-shape timing, Hz; names or globs (needs lowpass_hz: the
    "eyeBlink_*" = 15                   #   others' cutoff). Each marker is low-passed at the highest cutoff
    "mouth*" = 4                        #   of the shapes moving it, slower shapes are smoothed at theirs
                                        #   after the solve; live the causal filter runs per marker at
                                        #   cutoff / lowpass_hz its speed (facebank.timing)

    [stabilise]
    markers = ["Head_L", "Head_R", "Head_M", "NoseTop"]   # rigid head markers (take names)

    [virtual]                           # virtual markers that follow real ones (extra solve rows)
    vertices = [5012, 5013]             # chosen vertices, each inside a zone ...
    per_zone = 2                        # ... and/or this many spread over each zone
    [[virtual.zones]]
    marker = "MouthCorner_L"            # a real marker of the map
    radii = [1.0, 0.6, 0.6]             # ellipsoid semi-axes, model units
    offset = [0.0, 0.0, 0.0]            # centre relative to the marker's bound point
    rotate = [0.0, 0.0, 30.0]           # orientation, degrees, x-y-z Euler angles (extrinsic)
    falloff = "gaussian"                # "gaussian" | "linear" | "smooth" | "constant"
    sigma = 0.5
    weight = 0.5                        # row weight of the virtual markers it drives

    [subbanks.mouth]                    # regions solved on their own, blended per vertex
    markers = ["Chin", "MouthCorner_L"]
    expressions = ["jawOpen", "mouthSmile_L"]
    vertices = [1, 2, 3]                # core vertices, and/or
    ranges = [[4000, 5000]]             # half-open vertex ranges, and/or
    spheres = [{ centre = [0, -4, 10], radius = 3 }]
    # paint = "mouth.npy"               # or painted weights: .npy or text, one number per vertex
    border = 1.0                        # soft overlap grown around the core, model units

    [accessories.teeth]                 # an accessory bank driven by the face
    kind = "bank"
    source = "teeth"                    # folder of OBJs or .glb
    neutral = "teeth_neutral"
    bounds = { open = { hi = 1.0 } }
    [[accessories.teeth.drivers]]
    target = "open"                     # an expression of the teeth bank
    sources = { jawOpen = 1.0, mouthClose = -0.5 }   # face expressions or "<accessory>.<expression>"

    [accessories.eyeball_L]             # a rigid item
    kind = "rigid"
    anchors = [3411, 3412, 3420]        # face vertices it follows (>= 3)
    ranges = [[21000, 21500]]           # the bank's own vertices it moves, or
    # mesh = "glasses.obj"              # a separate mesh

    [eyelids.left]
    top = "LidUpper_L"                  # markers
    bottom = "LidLower_L"
    open = 1.05                         # calibrated lid distances, model units (default: the
    closed = 0.10                       #   neutral's and the closed shape's bound points)
    shapes = [{ at = 0.0, expression = "eyeBlink_L" }, { at = 0.5, expression = "eyeHalf_L" },
              { at = 1.0 }]             # 2-5 keys; no expression = the neutral
    overrides = ["eyeBlink_L"]          # solved weights replaced (default: the shapes' expressions)

Banks. ``Character.bank`` is the source bank as loaded. ``character_bank()`` is it after ``leave_out``,
splits and ``[bounds]``; ``solve_bank()`` is that minus the eyelid in-between shapes (keys strictly
between 0 and 1), which only the eyelid control drives. ``rig()`` turns the solver's weights into
the character's outputs (face weights with eyelid overrides, accessory weights, rigid transforms);
``pipeline()`` is the character's ``FramePipeline`` (solve + rig for a take or a live stream) and
``options()`` its file's solve options.

Sub-banks. With ``[subbanks]`` the face's weights are the blended bank's, named
``<region>.<expression>``; accessory drivers name those, or the plain expression (its first region),
and an eyelid overrides its expressions in every region that solves them.

Stabilisation markers given here win over the map file's ``[stabilise]`` table, which is used otherwise.

Modules: ``schema`` (TOML -> typed specs, one parser per table), ``model`` (specs -> the built
``Character``), ``write`` (the file ``register`` and ``transfer`` write: bank, map, the solve's tables).
"""

from .model import Character, apply_bounds, build_character, load_character, parse_character
from .schema import (BankSource, CharacterSpec, EyelidSpec, FilterSpec, NeutralSpec, SolveSpec, SplitSpec,
                     SubBankSpec, VirtualSpec, load_source, parse_spec)
from .write import CARRIED_TABLES, protocol_tables, template_tables, write_character

__all__ = ["Character", "CharacterSpec", "load_character", "parse_character", "parse_spec", "build_character",
           "apply_bounds", "load_source", "BankSource", "SplitSpec", "SubBankSpec", "VirtualSpec", "FilterSpec",
           "SolveSpec", "NeutralSpec", "EyelidSpec", "write_character", "protocol_tables",
           "template_tables", "CARRIED_TABLES"]
