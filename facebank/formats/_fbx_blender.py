"""Run by a Blender Python (``bpy``), never imported by facebank: build a scene from a prepared ``.npz``
and export it as FBX. ``facebank.formats.fbx`` writes the ``.npz`` and runs this file in a subprocess
(bpy is large, keeps global state and exists only for CPython 3.11), as

    python _fbx_blender.py -- SCENE.npz OUT.fbx
    blender --background --factory-startup --python _fbx_blender.py -- SCENE.npz OUT.fbx

It imports only bpy, numpy and the standard library. Everything it receives is already checked and in
Blender's frame (Z up, Blender units); it prints one line ``FBXOK <seconds>`` when the file is written.

The ``.npz`` holds ``meta`` (a JSON string: scene rate, frame range, unit scale, the objects) and per
object ``o<i>_points`` (V, 3) float32, ``o<i>_sizes`` (F,) and ``o<i>_verts`` (sum of sizes,) int32
polygons, ``o<i>_deltas`` (N, V, 3) float32 shape-key deltas, ``o<i>_weights`` (T, N) float64 and
``o<i>_pose`` (T, 4, 4) float64 local transforms per frame (empty when the object does not move), and
``o<i>_uv`` (V, 2) float32 texture coordinates (OBJ's: v = 0 at the bottom, as Blender's) when the
bank has them.
"""

import json
import os
import sys
import time

import numpy as np

import bpy

_LINEAR = 1  # bpy.types.Keyframe interpolation enum value of 'LINEAR'


def _keys(fc, frames: np.ndarray, values: np.ndarray) -> None:
    """Key ``values`` at ``frames`` on the fcurve ``fc``, linear between keys (one foreach_set each)."""
    n = len(frames)
    fc.keyframe_points.add(n)
    co = np.empty((n, 2), dtype=np.float32)
    co[:, 0] = frames
    co[:, 1] = values
    kp = fc.keyframe_points
    kp.foreach_set("co", co.ravel())
    kp.foreach_set("handle_left", co.ravel())
    kp.foreach_set("handle_right", co.ravel())
    kp.foreach_set("interpolation", np.full(n, _LINEAR, dtype=np.int32))
    fc.update()


def _action(idblock, name: str):
    idblock.animation_data_create()
    act = bpy.data.actions.new(name)
    idblock.animation_data.action = act
    return act


def _fcurve(act, idblock, path: str, index: int = 0):
    if hasattr(act, "fcurve_ensure_for_datablock"):  # Blender >= 4.4: slotted actions
        return act.fcurve_ensure_for_datablock(idblock, path, index=index)
    return act.fcurves.new(path, index=index)


def _quat_continuous(m: np.ndarray) -> np.ndarray:
    """Rotation parts of (T, 4, 4) rigid matrices -> (T, 4) quaternions w, x, y, z, sign-continuous."""
    r = m[:, :3, :3]
    out = np.empty((len(m), 4))
    for i, q in enumerate(r):
        out[i] = _mat_to_quat(q)
    flip = np.cumsum(np.concatenate([[0], (np.einsum("ti,ti->t", out[1:], out[:-1]) < 0).astype(int)])) % 2
    out[flip == 1] *= -1
    return out


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def build(data, meta: dict) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.name = meta["scene"]
    scene.render.fps = int(meta["fps"])
    scene.render.fps_base = float(meta["fps_base"])
    scene.unit_settings.system = "METRIC"
    scene.unit_settings.scale_length = float(meta["scale_length"])
    frames = np.arange(meta["frame_start"], meta["frame_end"] + 1, dtype=np.float64)
    scene.frame_start, scene.frame_end = int(frames[0]), int(frames[-1])
    objects = []
    for i, o in enumerate(meta["objects"]):
        pts = data[f"o{i}_points"].astype(np.float32)
        sizes = data[f"o{i}_sizes"].astype(np.int32)
        verts = data[f"o{i}_verts"].astype(np.int32)
        me = bpy.data.meshes.new(o["name"])
        me.vertices.add(len(pts))
        me.vertices.foreach_set("co", pts.ravel())
        me.loops.add(len(verts))
        me.loops.foreach_set("vertex_index", verts)
        me.polygons.add(len(sizes))
        me.polygons.foreach_set("loop_start", np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32))
        me.polygons.foreach_set("use_smooth", np.ones(len(sizes), dtype=bool))  # shaded smooth, as the glTF
        uv = data.get(f"o{i}_uv")
        if uv is not None and len(uv):
            layer = me.uv_layers.new(name="UVMap")
            layer.data.foreach_set("uv", uv[verts].astype(np.float32).ravel())  # per loop, from per vertex
        me.update(calc_edges=True)
        ob = bpy.data.objects.new(o["name"], me)
        scene.collection.objects.link(ob)
        if o["parent"] >= 0:
            ob.parent = objects[o["parent"]]
        objects.append(ob)
        names = o["shapes"]
        if names:
            deltas = data[f"o{i}_deltas"]
            ob.shape_key_add(name="Basis", from_mix=False)
            for j, n in enumerate(names):
                kb = ob.shape_key_add(name=n, from_mix=False)
                kb.data.foreach_set("co", (pts + deltas[j]).ravel())
                kb.slider_min, kb.slider_max = o["slider"][j]
                # muted while the exporter bakes: each frame's mesh then skips the shape mix (the
                # exporter reads every key's points and animated value, never the mix; FBX has no mute)
                kb.mute = True
            key = me.shape_keys
            key.use_relative = True
            w = data[f"o{i}_weights"]
            if len(w):
                act = _action(key, f"{o['name']}_shapes")
                for j, n in enumerate(names):
                    path = f'key_blocks["{bpy.utils.escape_identifier(n)}"].value'
                    _keys(_fcurve(act, key, path), frames, w[:, j])
        pose = data[f"o{i}_pose"]
        if len(pose):
            ob.rotation_mode = "QUATERNION"
            act = _action(ob, f"{o['name']}_motion")
            q = _quat_continuous(pose)
            for k in range(3):
                _keys(_fcurve(act, ob, "location", k), frames, pose[:, k, 3])
            for k in range(4):
                _keys(_fcurve(act, ob, "rotation_quaternion", k), frames, q[:, k])


def _fcurves_of(ad) -> list:
    """The fcurves an id plays: its action's slot (Blender >= 4.4) or the action's own list."""
    if ad is None or ad.action is None:
        return []
    act = ad.action
    if getattr(act, "layers", None):
        slot = getattr(ad, "action_slot", None)
        return [fc for layer in act.layers for strip in layer.strips
                for cb in ([strip.channelbag(slot)] if slot is not None else []) if cb is not None
                for fc in cb.fcurves]
    return list(act.fcurves)


def import_gltf(meta: dict) -> None:
    """A user's avatar with the take appended: Blender's glTF importer at the take's rate, the take's
    action only (the avatar's own animations and the importer's NLA tracks are dropped)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = int(meta["fps"])
    scene.render.fps_base = float(meta["fps_base"])
    bpy.ops.import_scene.gltf(filepath=meta["gltf"], disable_bone_shape=True)  # no display-shape mesh
    scene.frame_start, scene.frame_end = int(meta["frame_start"]), int(meta["frame_end"])
    scene.name = meta["take"]
    take = bpy.data.actions.get(meta["take"])
    ids = list(bpy.data.objects) + [k for k in bpy.data.shape_keys]
    for idb in ids:
        ad = idb.animation_data
        if ad is None:
            continue
        for track in list(ad.nla_tracks):
            ad.nla_tracks.remove(track)
        if ad.action is not None and ad.action != take:
            ad.action = None
    for key in bpy.data.shape_keys:
        # the exporter bakes each key's value, which its slider range clamps: widen it to the take's
        for fc in _fcurves_of(key.animation_data):
            if fc.data_path.startswith("key_blocks[") and fc.data_path.endswith("].value"):
                kb = key.path_resolve(fc.data_path.rsplit(".", 1)[0])
                vals = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
                fc.keyframe_points.foreach_get("co", vals)
                kb.slider_min = float(np.clip(min(kb.slider_min, vals[1::2].min()), -10, 10))
                kb.slider_max = float(np.clip(max(kb.slider_max, vals[1::2].max()), -10, 10))
        for kb in key.key_blocks:
            kb.mute = True  # see build(): the exporter never reads the mix


def export(path: str, *, avatar: bool = False) -> None:
    # Z up, -Y forward in Blender -> Y up, Z forward in the file, baked into the data ("apply transform")
    # so the file's mesh and transforms are the bank's own coordinates; every frame keyed, none simplified.
    # An avatar's armature keeps the conversion on its root instead (Blender bakes it wrongly into bones).
    types = {"MESH", "EMPTY", "ARMATURE"} if avatar else {"MESH", "EMPTY"}
    bpy.ops.export_scene.fbx(filepath=path, use_selection=False, object_types=types,
                             apply_unit_scale=True, apply_scale_options="FBX_SCALE_NONE",
                             axis_forward="-Z", axis_up="Y", bake_space_transform=not avatar,
                             use_mesh_modifiers=False, mesh_smooth_type="FACE", add_leaf_bones=False,
                             bake_anim=True, bake_anim_use_all_bones=False, bake_anim_use_nla_strips=False,
                             bake_anim_use_all_actions=False, bake_anim_force_startend_keying=True,
                             bake_anim_step=1.0, bake_anim_simplify_factor=0.0, use_custom_props=False,
                             path_mode="AUTO", use_metadata=True)


def main(argv: list[str]) -> int:
    args = argv[argv.index("--") + 1:] if "--" in argv else argv[1:]
    if len(args) != 2:
        print("usage: _fbx_blender.py -- SCENE.npz OUT.fbx", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    with np.load(args[0], allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"]))
    if meta["mode"] == "gltf":
        import_gltf(meta)
    else:
        build(data, meta)
    t1 = time.perf_counter()
    export(os.path.abspath(args[1]), avatar=meta["mode"] == "gltf")
    print(f"FBXOK build {t1 - t0:.3f} s, export {time.perf_counter() - t1:.3f} s", flush=True)
    return 0


if __name__ == "__main__":
    code = main(sys.argv)
    sys.stdout.flush()
    os._exit(code)  # skip Blender's own teardown (seconds, and nothing left to save)
