"""Run by Blender's Python (``bpy``), not by pytest: import an FBX with Blender's importer in a fresh
scene and write what it made of it to OUT.npz: per object its world matrix at every frame of the
scene; per mesh object its shape-key names and positions, every shape key's fcurve keys and evaluated
value at every frame, and its evaluated world positions at chosen frames; the scene's rate and range,
and the file's own settings and take (read with the importer's parser).

    python fbx_probe.py -- FILE.fbx OUT.npz FRAME[,FRAME...]

A ``.glb`` is imported with Blender's glTF importer instead (the scene rate and range set from the
animation's ``extras.facebank``, as the README says), for comparing an FBX with the GLB it came from.
"""

import json
import sys

import numpy as np

import bpy

from blender_probe import _fcurves  # the same reading of an action (this folder is on sys.path)

_KTIME = 46186158000  # FBX time units a second


def _props(elem) -> dict:
    p70 = next(e for e in elem.elems if e.id == b"Properties70")
    out = {}
    for p in p70.elems:
        if len(p.props) > 4:
            v = p.props[4]
            out[p.props[0].decode()] = v.decode() if isinstance(v, bytes) else v
    return out


def _file_settings(path) -> tuple[dict, list]:
    """The file's GlobalSettings (axes, unit, time mode, rate) and its animation stacks (name, start and
    stop in FBX time), read with the importer's own parser."""
    from io_scene_fbx import parse_fbx

    root, _ = parse_fbx.parse(path)
    gs = next(e for e in root.elems if e.id == b"GlobalSettings")
    objects = next(e for e in root.elems if e.id == b"Objects")
    stacks = [[e.props[1].decode().split("\x00")[0], _props(e).get("LocalStart", 0), _props(e).get("LocalStop", 0)]
              for e in objects.elems if e.id == b"AnimationStack"]
    return _props(gs), stacks


def _import_glb(path, scene) -> None:
    with open(path, "rb") as fh:
        data = fh.read()
    n = int.from_bytes(data[12:16], "little")
    hint = json.loads(data[20:20 + n])["animations"][-1]["extras"]["facebank"]
    fps = hint["fps"]
    scene.render.fps, scene.render.fps_base = max(1, round(fps)), max(1, round(fps)) / fps
    bpy.ops.import_scene.gltf(filepath=path, disable_bone_shape=True)  # as facebank's FBX writer imports it
    scene.frame_start, scene.frame_end = 0, hint["frames"] - 1
    for key in bpy.data.shape_keys:  # the importer's sliders clamp to 0..1; the reference plays the take
        for kb in key.key_blocks:
            kb.slider_min, kb.slider_max = -10.0, 10.0


def main(path, out, probe):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    settings, stacks = {}, []
    if path.lower().endswith(".glb"):
        _import_glb(path, scene)
    else:
        bpy.ops.import_scene.fbx(filepath=path, anim_offset=0.0)  # keys where the file has them
        settings, stacks = _file_settings(path)
        # the importer keeps Blender's default range: set it from the take's (the animation stack's) span
        rate = scene.render.fps / scene.render.fps_base
        scene.frame_start, scene.frame_end = (round(stacks[0][1] / _KTIME * rate),
                                              round(stacks[0][2] / _KTIME * rate))
    meta = {"fps": scene.render.fps, "fps_base": scene.render.fps_base, "settings": settings, "stacks": stacks,
            "range": [scene.frame_start, scene.frame_end], "objects": {}}
    arrays = {}
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    meshes = [ob for ob in bpy.data.objects if ob.type == "MESH"]
    world = {ob.name: [] for ob in bpy.data.objects}
    for f in frames:
        scene.frame_set(f)
        for ob in bpy.data.objects:
            world[ob.name].append(np.array(ob.matrix_world))
    for i, ob in enumerate(bpy.data.objects):
        o = {"index": i, "type": ob.type, "parent": ob.parent.name if ob.parent else None,
             "fcurves": sorted(f"{f.data_path}[{f.array_index}]" for f in _fcurves(ob.animation_data))}
        arrays[f"o{i}_world"] = np.asarray(world[ob.name])
        if ob.type == "MESH":
            me = ob.data
            n = len(me.vertices)
            co = np.empty(n * 3, dtype=np.float32)
            me.vertices.foreach_get("co", co)
            arrays[f"o{i}_mesh"] = co.reshape(n, 3)
            arrays[f"o{i}_polys"] = np.array([p.loop_total for p in me.polygons])
            loops = np.empty(len(me.loops), dtype=np.int32)
            me.loops.foreach_get("vertex_index", loops)
            arrays[f"o{i}_loops"] = loops
            if me.uv_layers.active is not None:
                uv = np.empty(len(me.loops) * 2, dtype=np.float32)
                me.uv_layers.active.data.foreach_get("uv", uv)
                arrays[f"o{i}_uv"] = uv.reshape(-1, 2)
            smooth = np.empty(len(me.polygons), dtype=bool)
            me.polygons.foreach_get("use_smooth", smooth)
            arrays[f"o{i}_smooth"] = smooth
            sk = me.shape_keys
            o["keys"] = [] if sk is None else [k.name for k in sk.key_blocks]
            if sk is not None:
                for j, kb in enumerate(sk.key_blocks):
                    kb.data.foreach_get("co", co)
                    arrays[f"o{i}_key{j}"] = co.reshape(n, 3).copy()
                curves = {}
                for fc in _fcurves(sk.animation_data):
                    pts = np.empty(len(fc.keyframe_points) * 2, dtype=np.float32)
                    fc.keyframe_points.foreach_get("co", pts)
                    curves[fc.data_path] = pts.reshape(-1, 2)
                o["shape_fcurves"] = []
                for j, (dp, pts) in enumerate(sorted(curves.items())):
                    o["shape_fcurves"].append(dp)
                    arrays[f"o{i}_curve{j}"] = pts
                # the evaluated values at every frame (what a player shows)
                vals = []
                for f in frames:
                    scene.frame_set(f)
                    vals.append([kb.value for kb in sk.key_blocks])
                arrays[f"o{i}_values"] = np.asarray(vals)
        meta["objects"][ob.name] = o
    # evaluated world positions at the probe frames (shape keys and transforms applied)
    dg = bpy.context.evaluated_depsgraph_get()
    for f in probe:
        scene.frame_set(f)
        dg.update()
        for i, ob in enumerate(meshes):
            ev = ob.evaluated_get(dg)
            me = ev.to_mesh()
            co = np.empty(len(me.vertices) * 3, dtype=np.float32)
            me.vertices.foreach_get("co", co)
            m = np.array(ev.matrix_world)
            arrays[f"eval_{ob.name}_{f}"] = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
            ev.to_mesh_clear()
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(out, **arrays)
    print("PROBEOK")


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    main(args[0], args[1], [int(x) for x in args[2].split(",") if x])
