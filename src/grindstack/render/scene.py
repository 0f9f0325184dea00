"""The Blender scene (``bpy``, imported lazily): the meshes read, the objects, materials,
lights, camera, shadow catcher and world made from the pure scene steps.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from grindstack import meshio
from grindstack.render.scene_plan import (
    SceneSettings,
    area_light_pose,
    camera_placement,
    cycles_settings,
    playback_rate,
    render_settings,
    scene_framing,
    shadow_plane,
    studio_lights,
    turn_keyframes,
)


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(n, 3)`` float (mm) and triangles ``(m, 3)`` int of a PLY, STL, OBJ or
    ``.glb`` file (:func:`grindstack.meshio.read_mesh`), with ``bpy`` loaded first, as
    pymeshlab (STL, OBJ) must come after it in a process that renders.

    Parameters
    ----------
    path : Path
        The mesh file.
    """
    if Path(path).suffix.lower() not in (".ply", ".glb"):
        import bpy  # noqa: F401  # must load before pymeshlab (Embree symbol clash)
    return meshio.read_mesh(Path(path))


def _new_mesh_object(name: str, verts: np.ndarray, faces: np.ndarray):
    import bpy

    me = bpy.data.meshes.new(name)
    nv, nf = len(verts), len(faces)
    me.vertices.add(nv)
    me.vertices.foreach_set("co", np.ascontiguousarray(verts, np.float32).ravel())
    me.loops.add(3 * nf)
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, np.int32).ravel())
    me.polygons.add(nf)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    me.update(calc_edges=True)
    me.validate(clean_customdata=False)
    if hasattr(me, "shade_smooth"):
        me.shade_smooth()
    else:  # pragma: no cover - Blender < 4.1
        me.polygons.foreach_set("use_smooth", np.ones(nf, bool))
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _material(name: str, colour, roughness: float):
    import bpy

    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # pragma: no cover - older Blender
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Base Color"].default_value = (*[float(c) for c in colour[:3]], 1.0)
    bsdf.inputs["Roughness"].default_value = float(roughness)
    bsdf.inputs["Subsurface Weight"].default_value = 0.0
    bsdf.inputs["Metallic"].default_value = 0.0
    mat.diffuse_color = (*[float(c) for c in colour[:3]], 1.0)
    return mat


def _look_at_matrix(location, right, up, back):
    from mathutils import Matrix

    m = Matrix.Identity(4)
    for i in range(3):
        m[i][0], m[i][1], m[i][2], m[i][3] = right[i], up[i], back[i], location[i]
    return m


def _add_area_light(name, centre, direction, distance, size, power):
    """A disk area light at :func:`area_light_pose`, shining at the centre."""
    import bpy

    pos, x, y, z = area_light_pose(centre, direction, distance)
    light = bpy.data.lights.new(name, type="AREA")
    light.shape = "DISK"
    light.size = float(size)
    light.energy = float(power)
    obj = bpy.data.objects.new(name, light)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = _look_at_matrix(pos, x, y, z)
    return obj


def _fcurves(obj) -> list:
    """The F-curves of an object's action (Blender 5's layered actions)."""
    ad = obj.animation_data
    act = ad.action if ad else None
    if act is None:
        return []
    curves = []
    for layer in act.layers:
        for strip in layer.strips:
            bag = strip.channelbag(ad.action_slot)
            if bag is not None:
                curves += list(bag.fcurves)
    return curves


def _apply_settings(target, settings: dict) -> None:
    """Set ``target``'s attributes in order; a dict value sets a nested struct's."""
    for name, value in settings.items():
        if isinstance(value, dict):
            _apply_settings(getattr(target, name), value)
        else:
            setattr(target, name, value)


def _empty_mm_scene():
    """Empty the Blender session; its scene ``turntable`` in mm (1 Blender unit = 1 mm)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.preferences.edit.keyframe_new_interpolation_type = "LINEAR"
    scene = bpy.context.scene
    scene.name = "turntable"
    us = scene.unit_settings
    us.system = "METRIC"
    us.length_unit = "MILLIMETERS"
    us.scale_length = 0.001  # 1 Blender unit = 1 mm
    return scene


def _add_parts(scene, parts: list[tuple], centre_mm: np.ndarray, radius_mm: float, roughness: float):
    """The pivot (an empty at the centre) and the parts, each with its material, under it."""
    import bpy

    pivot = bpy.data.objects.new("turntable_pivot", None)
    pivot.empty_display_type = "PLAIN_AXES"
    pivot.empty_display_size = radius_mm * 0.3
    scene.collection.objects.link(pivot)
    pivot.location = tuple(centre_mm)
    for name, v, f, colour in parts:
        obj = _new_mesh_object(name, v, f)
        obj.data.materials.append(_material(f"{name}_material", colour, roughness))
        obj.parent = pivot
        obj.location = tuple(-centre_mm)
    return pivot


def _key_turn(scene, pivot, settings: SceneSettings) -> None:
    """Linear keyframes: rotation 0 at frame 1, a full turn at frame frames + 1."""
    ai, end = turn_keyframes(settings.axis, settings.direction)
    pivot.rotation_mode = "XYZ"
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    pivot.keyframe_insert("rotation_euler", index=ai, frame=1)
    pivot.rotation_euler = end
    pivot.keyframe_insert("rotation_euler", index=ai, frame=settings.frames + 1)
    # Blender's keyframes are Bezier (ease in/out) whatever the preference says: frame i
    # would show 56° instead of 90° at a quarter turn. Make them linear, so frame i is at
    # 360 i / frames degrees, as the X-ray's.
    for fc in _fcurves(pivot):
        for key in fc.keyframe_points:
            key.interpolation = "LINEAR"
    scene.frame_start, scene.frame_end = 1, settings.frames
    scene.render.fps, scene.render.fps_base = playback_rate(settings.fps)


def _add_camera(scene, placement: dict, ortho_mm: float) -> None:
    """The orthographic camera at ``placement`` (:func:`camera_placement`)."""
    import bpy

    cam_data = bpy.data.cameras.new("camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = ortho_mm
    cam_data.sensor_fit = "AUTO"
    cam_data.clip_start = placement["clip_start"]
    cam_data.clip_end = placement["clip_end"]
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    cam.matrix_world = _look_at_matrix(placement["location"], placement["right"], placement["up"],
                                       placement["back"])
    scene.camera = cam


def _add_shadow_catcher(centre_mm: np.ndarray, radius_mm: float, axis_index: int) -> None:
    import bpy

    size, location, rotation = shadow_plane(centre_mm, radius_mm, axis_index)
    bpy.ops.mesh.primitive_plane_add(size=size, location=location)
    plane = bpy.context.active_object
    plane.name = "shadow_catcher"
    plane.rotation_euler = rotation
    plane.is_shadow_catcher = True


def _add_world(scene, background) -> None:
    import bpy

    world = bpy.data.worlds.new("background")
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (*[float(c) for c in background[:3]], 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world


def _set_render_and_colour(scene, settings: SceneSettings) -> None:
    """Cycles, the output format and the AgX view transform."""
    _apply_settings(scene.render, render_settings(settings))
    _apply_settings(scene.cycles, cycles_settings(settings))
    scene.view_settings.view_transform = "AgX"
    with contextlib.suppress(TypeError, ValueError):
        scene.view_settings.look = "AgX - Medium High Contrast"


def build_scene(parts: list[tuple[str, np.ndarray, np.ndarray, tuple]], settings: SceneSettings) -> dict:
    """Build the turntable scene in the current (emptied) Blender session.

    Parameters
    ----------
    parts : list of (name, vertices_mm, triangles, colour)
        The meshes (vertices in mm) and their linear RGB colours.
    settings : SceneSettings
        Frames, rate, resolution, Cycles and look.

    Returns
    -------
    The framing (:func:`scene_framing`).
    """
    scene = _empty_mm_scene()
    framing = scene_framing(np.concatenate([p[1] for p in parts]), settings.resolution)
    centre, radius = np.asarray(framing["centre_mm"]), framing["radius_mm"]
    pivot = _add_parts(scene, parts, centre, radius, settings.roughness)
    _key_turn(scene, pivot, settings)
    cam = camera_placement(centre, radius, settings.axis, settings.elevation_deg)
    _add_camera(scene, cam, framing["ortho_scale_mm"])
    for name, direction, distance, size, power in studio_lights(radius, cam["right"], cam["up"], cam["back"]):
        _add_area_light(name, centre, direction, distance, size, power)
    if settings.shadow_catcher:
        _add_shadow_catcher(centre, radius, "xyz".index(settings.axis))
    _add_world(scene, settings.background)
    _set_render_and_colour(scene, settings)
    return framing
