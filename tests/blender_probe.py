"""Run by Blender's Python (``bpy``), not by pytest: import a GLB the way the README says and print what
Blender made of it as one JSON line (``JSON{...}``): per object its shape keys, the keyframes of its
shape-key and transform fcurves, and the scene's frame rate and range.

    python blender_probe.py FILE.glb   (the scene rate and range come from the animation's extras)
"""

import json
import sys

import bpy


def _fcurves(ad):
    """The fcurves an object or shape-key datablock plays: its action's slot (Blender >= 4.4) or the
    action's own list (older)."""
    if ad is None or ad.action is None:
        return []
    action = ad.action
    if getattr(action, "layers", None):
        slot = getattr(ad, "action_slot", None)
        out = []
        for layer in action.layers:
            for strip in layer.strips:
                cb = strip.channelbag(slot) if slot is not None else None
                if cb is not None:
                    out += list(cb.fcurves)
        return out
    return list(action.fcurves)


def _glb_hint(path):
    with open(path, "rb") as fh:
        data = fh.read()
    n = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + n])
    return doc["animations"][-1].get("extras", {}).get("facebank", {})


def main(path):
    hint = _glb_hint(path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    # README: set the scene's rate to the take's before importing, its range after
    fps = hint["fps"]
    scene.render.fps, scene.render.fps_base = max(1, round(fps)), max(1, round(fps)) / fps
    bpy.ops.import_scene.gltf(filepath=path)
    scene.frame_start, scene.frame_end = 0, hint["frames"] - 1  # the importer keys time t at frame t * fps
    res = {"fps": scene.render.fps / scene.render.fps_base, "range": [scene.frame_start, scene.frame_end],
           "objects": {}}
    for ob in bpy.data.objects:
        o = {"type": ob.type, "parent": ob.parent.name if ob.parent else None}
        if ob.type == "MESH" and ob.data.shape_keys:
            sk = ob.data.shape_keys
            o["keys"] = [k.name for k in sk.key_blocks]
            o["shape_fcurves"] = {f.data_path: [list(p.co) for p in f.keyframe_points]
                                  for f in _fcurves(sk.animation_data)}
        o["fcurves"] = {f"{f.data_path}[{f.array_index}]": [list(p.co) for p in f.keyframe_points]
                        for f in _fcurves(ob.animation_data)}
        res["objects"][ob.name] = o
    print("JSON" + json.dumps(res))


if __name__ == "__main__":
    main(sys.argv[-1])
