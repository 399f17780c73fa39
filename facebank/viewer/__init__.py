"""The browser viewer: the character shaded in 3D on the browser's GPU, its markers and mask, live weights.

``start_viewer(bank, binding)`` serves the page on 127.0.0.1 and returns a ``ViewerServer``; its
``session`` (``ViewerSession``) holds what the page edits: the mask solve (``mask.py``, through the frame
pipeline), bounds, gains, keys and the timeline. ``facebank view`` and ``facebank live --view`` are thin layers over it.
"""

from __future__ import annotations

from .mask import MaskOptions, MaskSolver
from .server import (MESSAGE_TYPES, STATIC, Key, Timeline, ViewerServer, ViewerSession, interpolate_keys, load_timeline,
                     mask_edges, sample_keys, start_viewer)

__all__ = ["MESSAGE_TYPES", "start_viewer", "ViewerServer", "ViewerSession", "Timeline", "Key", "load_timeline",
           "interpolate_keys", "sample_keys", "mask_edges", "MaskOptions", "MaskSolver", "STATIC"]
