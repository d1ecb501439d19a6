"""Localize Clip: every frame of a movie or image sequence into one camera (``cwloc.clip``),
keyframed per frame, with the clip as its background (a MovieClip for a movie, an image
sequence otherwise) and the scene's frame range and rate set from the clip. The engine runs
in a worker thread (modal operator, Esc cancels); each frame is kept in a results stream in
the extension's storage as it is done, so running it again resumes where it stopped. In
background mode the same job runs in execute()."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import bpy
from mathutils import Matrix

from cwloc.clip.read import Clip, open_clip
from cwloc.clip.run import ClipResult, localize_clip
from cwloc.errors import CwlocError
from cwloc.params import ClipParams, param_info
from cwloc.results import ResultStream

from . import roots, storage
from .camera import pinhole_intrinsics, pinhole_settings, world_from_camera
from .camera_objects import new_camera_data, new_camera_object, set_display, set_scene_camera
from .importer import to_object_mode
from .localize_op import ModalJob, build_request, poll_model_job
from .props import _prop
from .worker import BackgroundJob, Request

log = logging.getLogger(__name__)

CLIP = "cwloc_clip"  # on the clip's camera: the clip's path
FRAME_STATUS = "cwloc_frame_status"  # {scene frame: localized | interpolated | lost}
INTERPOLATED = "cwloc_interpolated_frames"  # scene frames whose pose is interpolated


class ClipJob(BackgroundJob):
    """The clip localized off the main thread (:meth:`start`) or in it (:meth:`run`)."""

    name = "cwloc-clip"

    def __init__(self, request: Request, clip: Clip) -> None:
        super().__init__(request)
        self.clip = clip
        self.result: ClipResult | None = None
        self.index_key = ""

    def _run(self) -> None:
        req, clip = self.request, self.clip
        loc = self.open_localizer()
        self.index_key = loc.key
        intrinsics = next(iter(req.intrinsics.values()), None) if len(req.intrinsics) == 1 else None
        run = {"model": req.sparse, "index_key": loc.key, "clip": str(clip.path),
               "params": req.params.to_dict(), "clip_params": clip.params.to_dict(),
               "intrinsics": intrinsics.to_dict() if intrinsics else None}  # fmt: skip
        stream = ResultStream(stream_file(run), run, len(clip.indices), True)

        def progress(stage: str, fraction: float) -> None:
            self.status, self.fraction = f"{clip.path.name}: {stage}", fraction

        try:
            self.result = localize_clip(loc, clip, req.params, intrinsics, stream, progress,
                                        self.cancel)  # fmt: skip
        finally:
            stream.close()
        self.fraction = 1.0


def stream_file(run: dict) -> Path:
    """The results stream of one clip run in the extension's storage (keyed by the run)."""
    key = hashlib.sha1(json.dumps(run, sort_keys=True).encode()).hexdigest()[:16]
    folder = storage.root() / "clips"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{Path(run['clip']).stem}-{key}.jsonl"


def scene_frame(clip_index: int) -> int:
    """The scene frame of a clip frame: the clip's first frame is scene frame 1 (as a
    MovieClip's frame 1 is the movie's first)."""
    return clip_index + 1


def animate_clip(scene: bpy.types.Scene, root: bpy.types.Object, result: ClipResult,
                 index_key: str) -> bpy.types.Object:  # fmt: skip
    """One camera under ``root`` keyframed at every posed frame (location, quaternion, and
    the lens when the focal changes during the clip: no single ``result.intrinsics``), the
    clip as its background, the scene's range and fps from the clip; interpolated frames
    listed in a custom property and marked on the timeline. All or nothing."""
    clip = result.clip
    posed = [f for f in result.frames if f.cam_from_world is not None and f.intrinsics]
    if not posed:
        raise CwlocError(f"{clip.path.name}: no frame localized")
    settings = pinhole_settings(pinhole_intrinsics(result.intrinsics or posed[0].intrinsics))
    zoom = result.intrinsics is None
    name = clip.path.stem if clip.kind == "movie" else clip.path.parent.name or clip.path.stem
    made: list = []
    try:
        data = new_camera_data(name, settings)
        made.append(data)
        set_display(data, float(root.get(roots.EXTENT, 10.0)))
        _background(data, clip, made)
        obj = new_camera_object(name, data, settings, posed[0].cam_from_world, root,
                                roots.photos_collection(root))  # fmt: skip
        made.append(obj)
        obj.rotation_mode = "QUATERNION"
        previous = None
        for f in posed:
            frame = scene_frame(f.frame.index)
            obj.matrix_basis = Matrix(world_from_camera(f.cam_from_world).tolist())
            q = obj.rotation_quaternion.copy()
            if previous is not None and q.dot(previous) < 0:  # the shorter way round
                q.negate()
            obj.rotation_quaternion, previous = q, q
            obj.keyframe_insert("location", frame=frame)
            obj.keyframe_insert("rotation_quaternion", frame=frame)
            if zoom:
                data.lens = pinhole_settings(pinhole_intrinsics(f.intrinsics)).lens
                data.keyframe_insert("lens", frame=frame)
        status = {str(scene_frame(f.frame.index)): f.status for f in result.frames}
        obj[CLIP] = str(clip.path)
        obj[FRAME_STATUS] = status
        obj[INTERPOLATED] = [int(k) for k, s in status.items() if s == "interpolated"]
        obj["cwloc_intrinsics"] = (result.intrinsics or posed[0].intrinsics).to_dict()
        obj["cwloc_focal_source"] = result.focal_source
        obj["cwloc_counts"] = result.counts()
        obj["cwloc_index_key"] = index_key
        for f in result.frames:
            if f.status != "localized":
                scene.timeline_markers.new(f"{f.status} {f.frame.name}",
                                           frame=scene_frame(f.frame.index))  # fmt: skip
    except BaseException:
        for block in reversed(made):
            _remove(block)
        raise
    frames = [scene_frame(i) for i in clip.indices]
    scene.frame_start, scene.frame_end = frames[0], frames[-1]
    fps = round(clip.fps)
    scene.render.fps, scene.render.fps_base = max(fps, 1), max(fps, 1) / clip.fps
    set_scene_camera(scene, obj)
    return obj


def _background(data: bpy.types.Camera, clip: Clip, made: list) -> None:
    """The clip behind the camera: a MovieClip, or the image sequence from its first file."""
    data.show_background_images = True
    bg = data.background_images.new()
    bg.frame_method = "STRETCH"
    bg.alpha, bg.display_depth = 1.0, "BACK"
    if clip.kind == "movie":
        movie = bpy.data.movieclips.load(str(clip.path))
        made.append(movie)
        movie.frame_start = scene_frame(0)
        bg.source, bg.clip = "MOVIE_CLIP", movie
        bg.use_camera_clip = False
        return
    image = bpy.data.images.load(str(clip.files[0]))
    made.append(image)
    image.source = "SEQUENCE"
    bg.source, bg.image = "IMAGE", image
    user = bg.image_user
    user.frame_start, user.frame_duration = scene_frame(0), clip.count
    # Blender numbers the files from the first one's number: frame s shows number
    # s − frame_start + 1 + offset, which must be the clip index's file
    user.frame_offset = _file_number(clip.files[0]) - 1
    user.use_auto_refresh = True


def _file_number(path: Path) -> int:
    digits = "".join(c if c.isdigit() else " " for c in path.stem).split()
    return int(digits[-1]) if digits else 0


def _remove(block) -> None:
    kinds = (
        (bpy.types.Object, bpy.data.objects),
        (bpy.types.Camera, bpy.data.cameras),
        (bpy.types.Image, bpy.data.images),
        (bpy.types.MovieClip, bpy.data.movieclips),
    )
    for kind, blocks in kinds:
        if isinstance(block, kind):
            blocks.remove(block)
            return


class CWLOC_OT_localize_clip(ModalJob, bpy.types.Operator):
    """Localize every frame of a clip (movie or image sequence) into one animated camera"""

    bl_idname = "cwloc.localize_clip"
    bl_label = "Localize Clip"
    bl_options = {"REGISTER", "UNDO"}
    __annotations__ = {
        "filepath": bpy.props.StringProperty(
            name="Clip",
            subtype="FILE_PATH",
            description="A movie file, a frame of an image sequence (frame_0001.png) or its folder",
        ),  # fmt: skip
        "filter_movie": bpy.props.BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"}),
        "filter_image": bpy.props.BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"}),
        "filter_folder": bpy.props.BoolProperty(default=True, options={"HIDDEN", "SKIP_SAVE"}),
        **{f.name: _prop(f) for f in param_info(ClipParams)},
    }

    _job: ClipJob | None = None

    @classmethod
    def poll(cls, context):
        return poll_model_job(cls, context)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            source = _clip_source(bpy.path.abspath(self.filepath))
            request = build_request(context, [source])
            clip = open_clip(source,
                             ClipParams(**{f.name: getattr(self, f.name)
                                           for f in param_info(ClipParams)}))  # fmt: skip
        except CwlocError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if not to_object_mode(context):
            self.report({"ERROR"}, "cannot leave the current mode to add a camera")
            return {"CANCELLED"}
        return self._launch(context, ClipJob(request, clip))

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            self._job.cancel.cancel()
            context.window_manager.cwloc.status = "Cancelling… (the frames done are kept)"
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        return self._tick(context)

    def _finish(self, context):
        self._stop(context)
        job, wm = self._job, context.window_manager
        if job.error or job.cancelled or job.result is None:
            message = job.error or "cancelled: run Localize Clip again to resume"
            wm.cwloc.status = message
            self.report({"ERROR"} if job.error else {"WARNING"}, message)
            return {"CANCELLED"}
        root = roots.find_root(context.scene, job.request.sparse, job.request.database)
        try:
            if root is None:
                raise CwlocError("the model's root object was removed")
            obj = animate_clip(context.scene, root, job.result, job.index_key)
        except (CwlocError, RuntimeError) as err:
            wm.cwloc.status = str(err)
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        c = job.result.counts()
        done = (f"{job.clip.path.name}: {c['localized']} frames localized ({c['tracked']} "
                f"tracked), {c['interpolated']} interpolated, {c['lost']} lost → camera "
                f"{obj.name}")  # fmt: skip
        wm.cwloc.progress, wm.cwloc.status = 1.0, done
        wm.cwloc.last_results = json.dumps(job.result.to_json())
        self.report({"INFO"}, done)
        return {"FINISHED"}


def _clip_source(path: str) -> str:
    """A file browser gives one file: a movie, or a frame of a sequence (its folder)."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp"):
        return str(p.parent)
    return path


CLASSES = (CWLOC_OT_localize_clip,)
register, unregister = bpy.utils.register_classes_factory(CLASSES)
