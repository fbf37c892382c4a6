"""facemorph VMC receiver: drive a mesh's shape keys live from ``facemorph capture --stream vmc://``.

Install: Edit > Preferences > Add-ons > Install..., pick a zip of this folder (or copy the folder into
Blender's add-ons directory), enable "facemorph VMC receiver". In the 3D view's sidebar (N), tab
"facemorph": pick the mesh, the port (default 39539), press Start. facemorph does the capture outside
Blender; each received OSC bundle sets the shape keys named like facemorph's shapes when
``/VMC/Ext/Blend/Apply`` arrives.

Self-contained: OSC is decoded here (Blender's Python has no python-osc).

Enabled, it also mends Blender's glTF import of a facemorph GLB (:class:`glTF2ImportUserExtension`,
a hook of Blender's own importer): a take fitted with the overdrive has correctives past weight 1,
and the importer (Blender 5.0) widens a shape key's slider range only to the animation's first value,
clamping the rest; the hook widens each key's range to all its animated values.
"""

from __future__ import annotations

import socket
import struct

bl_info = {
    "name": "facemorph VMC receiver",
    "author": "facemorph developers",
    "version": (0, 2, 0),
    "blender": (4, 0, 0),
    "location": "View3D > Sidebar > facemorph",
    "description": "Drive shape keys live from facemorph's VMC/OSC stream; keep overdriven weights on glTF import",
    "category": "Animation",
}

DEFAULT_PORT = 39539
POLL_SECONDS = 1.0 / 120.0


def _string(data: bytes, i: int) -> tuple[str, int]:
    end = data.index(b"\0", i)
    return data[i:end].decode("utf-8", "replace"), (end + 4) & ~3


def parse_osc(data: bytes) -> list[tuple[str, list]]:
    """Messages ``(address, args)`` of an OSC packet (bundles flattened, in order)."""
    if data.startswith(b"#bundle\0"):
        out, i = [], 16  # "#bundle\0" + 8-byte time tag
        while i + 4 <= len(data):
            (size,) = struct.unpack(">i", data[i : i + 4])
            out += parse_osc(data[i + 4 : i + 4 + size])
            i += 4 + size
        return out
    address, i = _string(data, 0)
    tags, i = _string(data, i) if i < len(data) else (",", i)
    args: list = []
    for tag in tags[1:]:
        if tag == "f":
            args.append(struct.unpack(">f", data[i : i + 4])[0])
            i += 4
        elif tag == "i":
            args.append(struct.unpack(">i", data[i : i + 4])[0])
            i += 4
        elif tag == "s":
            s, i = _string(data, i)
            args.append(s)
        elif tag in "TF":
            args.append(tag == "T")
    return [(address, args)]


class Receiver:
    """A non-blocking UDP socket and the pending blend values (applied on ``Apply``)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.pending: dict[str, float] = {}
        self.applied = 0

    def poll(self, obj) -> int:
        """Read every waiting packet; apply values to ``obj``'s shape keys; return bundles applied."""
        n = 0
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, OSError):
                break
            for address, args in parse_osc(data):
                if address == "/VMC/Ext/Blend/Val" and len(args) >= 2:
                    self.pending[str(args[0])] = float(args[1])
                elif address == "/VMC/Ext/Blend/Apply":
                    apply_values(obj, self.pending)
                    self.pending = {}
                    n += 1
        self.applied += n
        return n

    def close(self) -> None:
        self.sock.close()


def apply_values(obj, values: dict[str, float]) -> int:
    """Set the named shape keys of ``obj`` (missing names are ignored); returns keys set.

    Names match exactly, else case-insensitively: ARKit's own spelling is ``eyeBlinkLeft`` and many
    avatars name their keys ``EyeBlinkLeft`` (VRM perfect-sync clips)."""
    keys = obj.data.shape_keys.key_blocks if obj is not None and obj.data.shape_keys else {}
    folded = {k.name.lower(): k for k in keys} if keys else {}
    n = 0
    for name, value in values.items():
        key = keys[name] if name in keys else folded.get(name.lower())
        if key is not None:
            key.value = min(max(value, 0.0), 1.0)
            n += 1
    return n


def weight_range(values, n_targets: int, cubic: bool) -> list[tuple[float, float]]:
    """Per morph target, the (min, max) of a glTF weights sampler's output ``values`` (one float per
    target per key, key-major; CUBICSPLINE keys hold in-tangents, values, out-tangents)."""
    flat = [float(v[0]) if isinstance(v, (tuple, list)) else float(v) for v in values]
    stride, offset = (3 * n_targets, n_targets) if cubic else (n_targets, 0)
    cols = [flat[offset + t :: stride] for t in range(n_targets)]
    return [(min(col), max(col)) if col else (0.0, 0.0) for col in cols]


class glTF2ImportUserExtension:
    """Blender's glTF importer calls this for enabled add-ons: after a node's weights animation is
    made, each shape key's slider range is widened to the animation's values (Blender clamps a key's
    value to its range, and its importer widens it only to the first key's value)."""

    def gather_import_animation_weight_after_hook(self, vnode, animation, gltf):
        from io_scene_gltf2.io.imp.gltf2_io_binary import BinaryData

        obj, node_idx = getattr(vnode, "blender_object", None), getattr(vnode, "mesh_node_idx", None)
        if obj is None or node_idx is None or getattr(obj.data, "shape_keys", None) is None:
            return
        names = gltf.data.meshes[gltf.data.nodes[node_idx].mesh].shapekey_names
        keys = obj.data.shape_keys.key_blocks
        for channel in animation.channels:
            if channel.target.node != node_idx or channel.target.path != "weights":
                continue
            sampler = animation.samplers[channel.sampler]
            values = BinaryData.get_data_from_accessor(gltf, sampler.output)
            cubic = sampler.interpolation == "CUBICSPLINE"
            for name, (lo, hi) in zip(names, weight_range(values, len(names), cubic), strict=True):
                if name is not None and name in keys:
                    keys[name].slider_min = max(min(keys[name].slider_min, lo), -10.0)
                    keys[name].slider_max = max(keys[name].slider_max, min(hi, 10.0))  # Blender's limit


_state: dict = {}

try:
    import bpy
except ImportError:  # imported outside Blender (the parser is usable on its own)
    bpy = None

if bpy is not None:

    def _timer():
        rec = _state.get("receiver")
        if rec is None:
            return None
        scene = bpy.context.scene
        rec.poll(scene.facemorph_target)
        return POLL_SECONDS

    class FACEMORPH_OT_vmc_start(bpy.types.Operator):
        bl_idname = "facemorph.vmc_start"
        bl_label = "Start"
        bl_description = "Listen for facemorph's VMC stream and drive the target's shape keys"

        def execute(self, context):
            if _state.get("receiver") is None:
                try:
                    _state["receiver"] = Receiver(context.scene.facemorph_port)
                except OSError as exc:
                    self.report({"ERROR"}, f"cannot listen on port {context.scene.facemorph_port}: {exc}")
                    return {"CANCELLED"}
                bpy.app.timers.register(_timer)
            return {"FINISHED"}

    class FACEMORPH_OT_vmc_stop(bpy.types.Operator):
        bl_idname = "facemorph.vmc_stop"
        bl_label = "Stop"

        def execute(self, context):
            rec = _state.pop("receiver", None)
            if rec is not None:
                rec.close()
            return {"FINISHED"}

    class FACEMORPH_PT_vmc(bpy.types.Panel):
        bl_label = "facemorph VMC"
        bl_space_type = "VIEW_3D"
        bl_region_type = "UI"
        bl_category = "facemorph"

        def draw(self, context):
            layout = self.layout
            layout.prop(context.scene, "facemorph_target")
            layout.prop(context.scene, "facemorph_port")
            row = layout.row()
            row.operator("facemorph.vmc_start")
            row.operator("facemorph.vmc_stop")
            rec = _state.get("receiver")
            layout.label(text=f"listening, {rec.applied} frames" if rec else "stopped")

    _classes = (FACEMORPH_OT_vmc_start, FACEMORPH_OT_vmc_stop, FACEMORPH_PT_vmc)

    def register():
        for cls in _classes:
            bpy.utils.register_class(cls)
        bpy.types.Scene.facemorph_target = bpy.props.PointerProperty(
            type=bpy.types.Object, name="Mesh", poll=lambda self, obj: obj.type == "MESH")
        bpy.types.Scene.facemorph_port = bpy.props.IntProperty(name="Port", default=DEFAULT_PORT, min=1, max=65535)

    def unregister():
        bpy.ops.facemorph.vmc_stop() if _state.get("receiver") else None
        for cls in reversed(_classes):
            bpy.utils.unregister_class(cls)
        del bpy.types.Scene.facemorph_target
        del bpy.types.Scene.facemorph_port
