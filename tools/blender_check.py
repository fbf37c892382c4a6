"""Import a facemorph GLB in Blender (bpy) and report what Blender sees, as JSON on stdout.

Runs inside the Blender venv (bpy from PyPI):
python tools/blender_check.py FILE.glb FPS FRAME [FRAME ...] [--addon ADDON_PARENT_DIR]
Reports the shape-key names (without "Basis"), each key's value at the given scene frames, and the
head empty's world rotation matrix (Blender axes: Z up) at those frames, the mesh's UV layers and
the images the file brought (width, height).

Blender 5.0's glTF importer widens a shape key's slider range only to the animation's first value
(io_scene_gltf2/blender/imp/animation_weight.py takes the min and max of ``coords[1:2]``), and a
key's value is clamped to its slider range: weights past 1 (a finished model's overdrive) would be
cut there. The check reports the imported ``slider_max`` of each key; then, without ``--addon``, it
widens the sliders as a user would before sampling the values the file's animation holds. With
``--addon``, facemorph's add-on is enabled first, whose import hook widens them, and nothing else is.
"""

import json
import sys

import bpy


def main() -> int:
    args = sys.argv[1:]
    addon_dir = None
    if "--addon" in args:
        i = args.index("--addon")
        addon_dir, args = args[i + 1], args[:i] + args[i + 2:]
    path, fps = args[0], float(args[1])
    frames = [int(f) for f in args[2:]]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if addon_dir is not None:  # enabled as a user does, so the importer finds its hook
        import addon_utils

        sys.path.insert(0, addon_dir)
        addon_utils.enable("facemorph_vmc", default_set=True)
    scene = bpy.context.scene
    scene.render.fps = round(fps)  # the importer maps glTF seconds to frames with this
    scene.render.fps_base = scene.render.fps / fps
    bpy.ops.import_scene.gltf(filepath=path)
    meshes = [o for o in scene.objects if o.type == "MESH"]
    head = next((o for o in scene.objects if o.name.startswith("head")), None)
    mesh = meshes[0]
    keys = mesh.data.shape_keys.key_blocks if mesh.data.shape_keys else []
    names = [k.name for k in keys][1:]
    slider_max = [keys[n].slider_max for n in names]
    if addon_dir is None:
        for n in names:
            keys[n].slider_max = 10.0  # Blender's own limit
    values, rotations = [], []
    for f in frames:
        scene.frame_set(f)
        values.append([keys[n].value for n in names])
        m = head.matrix_world.to_3x3() if head is not None else None
        rotations.append([list(row) for row in m] if m is not None else None)
    print("FACEMORPH_JSON " + json.dumps({"names": names, "values": values, "rotations": rotations,
                                          "slider_max": slider_max,
                                          "meshes": len(meshes), "head": head.name if head else None,
                                          "uv_layers": len(mesh.data.uv_layers),
                                          "images": [list(img.size) for img in bpy.data.images],
                                          "vertices": len(mesh.data.vertices)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
