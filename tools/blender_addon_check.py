"""In Blender (bpy): register the facemorph VMC add-on, start it, feed it a recorded OSC bundle over
UDP, let it poll, and report the target's shape-key values as JSON.

Usage: python tools/blender_addon_check.py ADDON_PARENT_DIR BUNDLE.bin PORT
"""

import json
import socket
import sys
import time

import bpy


def main() -> int:
    addon_dir, bundle_path, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
    sys.path.insert(0, addon_dir)
    import facemorph_vmc

    bpy.ops.wm.read_factory_settings(use_empty=True)
    facemorph_vmc.register()
    bpy.ops.mesh.primitive_cube_add()
    obj = bpy.context.active_object
    obj.shape_key_add(name="Basis")
    # an avatar's keys: one as facemorph names it, one in perfect-sync spelling, one of its own
    for name in ("jawOpen", "EyeBlinkLeft", "brow_raise"):
        obj.shape_key_add(name=name)
    scene = bpy.context.scene
    scene.facemorph_target = obj
    scene.facemorph_port = port
    assert bpy.ops.facemorph.vmc_start() == {"FINISHED"}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.sendto(open(bundle_path, "rb").read(), ("127.0.0.1", port))
    rec = facemorph_vmc._state["receiver"]
    for _ in range(100):  # what the timer does, without running Blender's event loop
        if rec.poll(obj):
            break
        time.sleep(0.01)
    keys = obj.data.shape_keys.key_blocks
    print("FACEMORPH_JSON " + json.dumps({"values": {k.name: k.value for k in keys[1:]}, "applied": rec.applied}))
    bpy.ops.facemorph.vmc_stop()
    facemorph_vmc.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main())
