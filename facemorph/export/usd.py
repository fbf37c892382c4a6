"""USD export through usd-core: a UsdSkel rig with BlendShape prims and a SkelAnimation.

``/Face`` is a SkelRoot holding ``Skeleton`` (one joint, ``head``, animated with the head pose),
``Mesh`` (the neutral, cm -> metres via ``metersPerUnit = 0.01``, Y up) bound to it, one
``UsdSkel.BlendShape`` per shape (offsets = the effective deltas), and ``Anim``, a SkelAnimation
with time-sampled ``blendShapeWeights`` (gaps held, >= 0: past 1 where the fit overdrives) and the head's rotation and
translation. Time codes are frames at ``timeCodesPerSecond`` = the session's rate. The mesh is bound
to ``/Face/Looks/skin``, a UsdPreviewSurface with the same non-metallic skin as the GLB
(facemorph.export.material); a texture is written beside the file as ``<name>_texture.png`` and read
through a UsdUVTexture on the mesh's ``st`` primvar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import atomic_path, atomic_write
from .animation import pose_tracks, weight_track
from .material import Material, skin_material


def _token(name: str) -> str:
    safe = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return safe if safe and not safe[0].isdigit() else f"s_{safe}"


def write_usd(path: str | Path, session, fps: float | None = None, material: Material | None = None) -> Path:
    """Write ``.usda`` or ``.usd`` (written to a temp file, then renamed, with a plain file's mode)."""
    material = material or skin_material()
    path = Path(path)
    if fps is None:
        dt = np.diff(session.timestamps)
        fps = float(1.0 / np.median(dt)) if len(dt) else 30.0
    with atomic_path(path) as tmp:
        _write_stage(str(tmp), session, fps, material, path)
    return path


def _write_stage(tmp: str, session, fps: float, material: Material, path: Path) -> None:
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

    model = session.model
    stage = Usd.Stage.CreateNew(tmp)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)  # facemorph works in cm
    stage.SetTimeCodesPerSecond(fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(max(session.n_frames - 1, 0))
    root = UsdSkel.Root.Define(stage, "/Face")
    stage.SetDefaultPrim(root.GetPrim())
    skel = UsdSkel.Skeleton.Define(stage, "/Face/Skeleton")
    skel.CreateJointsAttr(["head"])
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    mesh = UsdGeom.Mesh.Define(stage, "/Face/Mesh")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(model.neutral.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(model.faces)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(model.faces.reshape(-1).tolist()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([0]))
    binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    tokens = [_token(n) for n in model.names]
    targets = []
    for tok, delta in zip(tokens, model.effective_deltas(), strict=True):
        shape = UsdSkel.BlendShape.Define(stage, f"/Face/Mesh/{tok}")
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(delta.astype(np.float32)))
        targets.append(shape.GetPath())
    binding.CreateBlendShapesAttr(tokens)
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    anim = UsdSkel.Animation.Define(stage, "/Face/Anim")
    anim.CreateJointsAttr(["head"])
    anim.CreateBlendShapesAttr(tokens)
    weights = weight_track(session.weights) if model.n_shapes else np.zeros((session.n_frames, 0))
    quat, trans = pose_tracks(session.pose)
    w_attr, r_attr = anim.CreateBlendShapeWeightsAttr(), anim.CreateRotationsAttr()
    t_attr, s_attr = anim.CreateTranslationsAttr(), anim.CreateScalesAttr()
    s_attr.Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)]))
    for i in range(session.n_frames):
        w_attr.Set(Vt.FloatArray([float(x) for x in weights[i]]), i)
        x, y, z, w = quat[i]
        r_attr.Set(Vt.QuatfArray([Gf.Quatf(float(w), float(x), float(y), float(z))]), i)
        t_attr.Set(Vt.Vec3fArray([Gf.Vec3f(*(float(v) for v in trans[i]))]), i)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    _bind_material(stage, mesh, material, path)
    stage.GetRootLayer().Save()
    del stage


def _bind_material(stage, mesh, material: Material, path: Path) -> None:
    """``/Face/Looks/<name>``: a UsdPreviewSurface (and its texture, written beside ``path``) bound to
    ``mesh``."""
    import cv2
    from pxr import Sdf, UsdGeom, UsdShade, Vt

    look = UsdShade.Material.Define(stage, f"/Face/Looks/{_token(material.name)}")
    shader = UsdShade.Shader.Define(stage, f"{look.GetPath()}/surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(float(material.metallic))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(material.roughness))
    colour = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    colour.Set(tuple(float(c) for c in material.base_colour))
    look.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    if material.texture is not None:
        image = path.with_name(f"{path.stem}_texture.png")
        with atomic_write(image) as fh:
            fh.write(cv2.imencode(".png", cv2.cvtColor(material.texture, cv2.COLOR_RGB2BGR))[1].tobytes())
        st = UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                              UsdGeom.Tokens.vertex)
        uv = np.asarray(material.texcoords, np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # USD's st has its origin at the image's bottom-left
        st.Set(Vt.Vec2fArray.FromNumpy(uv))
        reader = UsdShade.Shader.Define(stage, f"{look.GetPath()}/st")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
        tex = UsdShade.Shader.Define(stage, f"{look.GetPath()}/texture")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(image.name)
        tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        colour.ConnectToSource(tex.ConnectableAPI(), "rgb")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(look)
