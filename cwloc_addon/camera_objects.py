"""Blender camera objects from COLMAP cameras, and the scene camera with its render size."""

from __future__ import annotations

import os

import bpy
import numpy as np
from mathutils import Matrix

from cwloc.results import LocalizationResult, evidence_summary

from . import roots
from .background import Background
from .camera import SENSOR_MM, CameraSettings, pinhole_settings, world_from_camera

RESOLUTION = "cwloc_resolution"
PIXEL_ASPECT = "cwloc_pixel_aspect"


def new_camera_data(name: str, settings: CameraSettings) -> bpy.types.Camera:
    """A perspective camera datablock with the exact intrinsics of ``settings``."""
    data = bpy.data.cameras.new(name)
    data.type = "PERSP"
    data.lens_unit = "MILLIMETERS"
    data.sensor_width = data.sensor_height = SENSOR_MM
    data.sensor_fit = settings.sensor_fit
    data.lens = settings.lens
    data.shift_x = settings.shift_x
    data.shift_y = settings.shift_y
    return data


def set_display(data: bpy.types.Camera, extent: float) -> None:
    """Camera gizmo size and clipping range scaled to the model's extent."""
    data.display_size = 0.03 * extent
    data.clip_start = 1e-3 * extent
    data.clip_end = 20.0 * extent


def new_camera_object(
    name: str,
    data: bpy.types.Camera,
    settings: CameraSettings,
    cam_from_world: np.ndarray,
    root: bpy.types.Object,
    collection: bpy.types.Collection,
) -> bpy.types.Object:
    """A camera object posed in the model frame of ``root`` (its child), linked to collection."""
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    obj.parent = root
    obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_basis = Matrix(world_from_camera(cam_from_world).tolist())
    obj[RESOLUTION] = list(settings.resolution)
    obj[PIXEL_ASPECT] = list(settings.pixel_aspect)
    return obj


def set_scene_camera(scene: bpy.types.Scene, obj: bpy.types.Object) -> None:
    """Make ``obj`` the scene camera and, for a cwloc camera, match its render size."""
    scene.camera = obj
    if RESOLUTION in obj:
        render = scene.render
        render.resolution_x, render.resolution_y = (int(v) for v in obj[RESOLUTION])
        render.resolution_percentage = 100
        render.pixel_aspect_x, render.pixel_aspect_y = (float(v) for v in obj[PIXEL_ASPECT])


def create_photo_camera(
    root: bpy.types.Object,
    result: LocalizationResult,
    background: Background,
    index_key: str,
    name: str = "",
    collection: bpy.types.Collection | None = None,
) -> bpy.types.Object:
    """A camera named after the photo (or ``name``), under ``root``, with the photo as
    background image, in the root's localized photos (or ``collection``).

    All or nothing: on any failure the datablocks made so far are removed.
    """
    name = name or result.name
    settings = pinhole_settings(background.intrinsics)
    made: list = []
    try:
        data = new_camera_data(name, settings)
        made.append(data)
        set_display(data, float(root.get(roots.EXTENT, 10.0)))
        image = bpy.data.images.load(background.path, check_existing=not background.generated)
        if image.users == 0:
            made.append(image)
        if background.generated and image.packed_file is None:
            image.pack()
        data.show_background_images = True
        bg = data.background_images.new()
        bg.image = image
        bg.frame_method = "STRETCH"  # the image fills the frame exactly, whatever pixel aspect
        bg.alpha = 1.0
        bg.display_depth = "BACK"
        collection = collection or roots.photos_collection(root)
        obj = new_camera_object(name, data, settings, result.cam_from_world, root, collection)
        made.append(obj)
        store_result(obj, result, background, index_key)
    except BaseException:
        for block in reversed(made):
            _remove(block)
        raise
    return obj


def create_candidate_cameras(
    root: bpy.types.Object,
    result: LocalizationResult,
    candidates: list[tuple[LocalizationResult, Background]],
    index_key: str,
) -> list[bpy.types.Object]:
    """An ambiguous photo's cameras "<photo> ?1", "?2"… (``candidates``: the result posed at
    each place, best first, with its background) in a collection "<photo> (ambiguous)" among
    the root's localized photos. All or nothing."""
    coll = bpy.data.collections.new(f"{result.name} (ambiguous)")
    coll[roots.AMBIGUOUS] = result.photo
    roots.photos_collection(root).children.link(coll)
    made: list[bpy.types.Object] = []
    try:
        for k, (posed, background) in enumerate(candidates, 1):
            name = f"{result.name} ?{k}"
            made.append(create_photo_camera(root, posed, background, index_key, name, coll))
            made[-1][roots.CANDIDATE] = k
            made[-1]["cwloc_margin"] = float(result.margin)
            if result.candidates:  # without a rival the engine gives no candidate list
                made[-1]["cwloc_context_inliers"] = int(result.candidates[k - 1]["context_inliers"])
                made[-1]["cwloc_evidence"] = evidence_summary(result.candidates[k - 1])
    except BaseException:
        for obj in made:
            remove_camera(obj)
        bpy.data.collections.remove(coll)
        raise
    return made


def keep_candidate(obj: bpy.types.Object) -> bpy.types.Object:
    """Keep the candidate camera ``obj``: named after its photo, among the localized cameras,
    marked chosen; its rivals and their collection are removed."""
    groups = [c for c in obj.users_collection if roots.AMBIGUOUS in c]
    for coll in groups:
        for other in list(coll.objects):
            if other != obj and roots.CANDIDATE in other:
                remove_camera(other)
    photos = roots.photos_collection(obj.parent)
    if photos not in obj.users_collection:
        photos.objects.link(obj)
    for coll in groups:
        bpy.data.collections.remove(coll)
    obj["cwloc_chosen"] = obj.pop(roots.CANDIDATE)
    obj.name = obj.data.name = os.path.basename(obj[roots.PHOTO])
    return obj


def remove_camera(obj: bpy.types.Object) -> None:
    """Remove a camera object with its camera data and background images no longer used."""
    data = obj.data
    images = [bg.image for bg in data.background_images if bg.image is not None]
    bpy.data.objects.remove(obj)
    if data.users == 0:
        bpy.data.cameras.remove(data)
    for image in images:
        if image.users == 0:
            bpy.data.images.remove(image)


def store_result(
    obj: bpy.types.Object, result: LocalizationResult, background: Background, index_key: str
) -> None:
    """The localization result as custom properties of the camera object."""
    obj[roots.PHOTO] = result.photo
    obj["cwloc_status"] = result.status
    obj["cwloc_method"] = result.method
    obj["cwloc_num_inliers"] = int(result.num_inliers)
    obj["cwloc_mean_reprojection_error"] = float(result.mean_reprojection_error)
    obj["cwloc_focal_source"] = result.focal_source
    obj["cwloc_intrinsics"] = result.intrinsics.to_dict()
    obj["cwloc_background"] = background.path
    obj["cwloc_cam_from_world"] = np.asarray(result.cam_from_world).ravel().tolist()
    obj["cwloc_timings"] = {k: round(float(v), 6) for k, v in result.timings.items()}
    obj["cwloc_counts"] = {k: int(v) for k, v in result.counts.items()}
    obj["cwloc_passes"] = [pass_label(p) for p in result.passes]  # SIFT passes, coarse first
    obj["cwloc_refinement"] = refinement_label(result.refinement) if result.refinement else ""
    obj["cwloc_params"] = dict(result.params)
    obj["cwloc_index_key"] = index_key


def pass_label(p: dict) -> str:
    """One SIFT pass for the panel: size, octave, features, time, outcome."""
    return (f"{p['image_size']} px, octave {p['first_octave']}: {p['features']} features, "
            f"{p['seconds']:.2f} s, {p['status']}")  # fmt: skip


def refinement_label(r: dict) -> str:
    """The full-resolution refinement for the panel: crops, matches, inliers, time."""
    kept = "" if r["inliers"] else ", coarse pose kept"
    return (f"{r['crops']} crops, octave {r['octave']}: {r['matches']} matches, "
            f"{r['inliers']} inliers, {r['seconds']:.2f} s{kept}")  # fmt: skip


def _remove(block) -> None:
    collection = {
        bpy.types.Object: bpy.data.objects,
        bpy.types.Camera: bpy.data.cameras,
        bpy.types.Image: bpy.data.images,
    }
    for kind, blocks in collection.items():
        if isinstance(block, kind):
            blocks.remove(block)
