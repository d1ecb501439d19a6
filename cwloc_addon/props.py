"""Scene settings (every engine parameter, saved with the .blend), runtime state and presets."""

from __future__ import annotations

from pathlib import Path

import bpy
from bl_operators.presets import AddPresetBase

from cwloc.params import PRESET_LABELS, ParamInfo, preset

from . import roots
from .param_fields import ALL_FIELDS, set_params

PRESET_SUBDIR = "cwloc"


def _prop(field: ParamInfo):
    """The scene property of an engine parameter: its label and description from the
    dataclass field metadata."""
    if field.choices:
        items = [(c, c, "") for c in field.choices]
        return bpy.props.EnumProperty(
            name=field.label, items=items, default=field.default, description=field.description
        )
    kind = {int: bpy.props.IntProperty, float: bpy.props.FloatProperty,
            bool: bpy.props.BoolProperty}[field.type]  # fmt: skip
    return kind(name=field.label, default=field.default, description=field.description)


def _poll_root(self, obj: bpy.types.Object) -> bool:
    return roots.is_model_root(obj)


CwlocSettings = type(
    "CwlocSettings",
    (bpy.types.PropertyGroup,),
    {
        "__doc__": "cwloc settings of a scene: the model root and every engine parameter.",
        "__annotations__": {
            "model_root": bpy.props.PointerProperty(
                name="Model",
                type=bpy.types.Object,
                poll=_poll_root,
                description="Root empty of an imported COLMAP model",
            ),
            "intrinsics_file": bpy.props.StringProperty(
                name="Intrinsics",
                subtype="FILE_PATH",
                description="Optional hloc file 'name MODEL width height params...' for the photos",
            ),
            "cache_dir": bpy.props.StringProperty(
                name="Index cache",
                subtype="DIR_PATH",
                description="Folder of this scene's index cache (empty: the storage folder of "
                "the Preferences)",
            ),
            "image_dir": bpy.props.StringProperty(
                name="Undistorted photos",
                subtype="DIR_PATH",
                description="Folder for undistorted / EXIF-rotated copies (empty: the storage "
                "folder of the Preferences); the copies are also packed into the .blend",
            ),
            "pack_photos": bpy.props.BoolProperty(
                name="Pack photos",
                description="Pack each localized photo into the .blend (it then opens anywhere)",
            ),
            "relative_paths": bpy.props.BoolProperty(
                name="Relative paths",
                default=True,
                description="Link photos by a path relative to the .blend",
            ),
            "check_image": bpy.props.BoolProperty(
                name="Check image",
                default=True,
                description="Write a check image per localized photo (the model's points seen "
                "from the found camera over the photo) and show it in the panel",
            ),
            "check_blend": bpy.props.FloatProperty(
                name="Points over photo",
                default=0.6,
                min=0.0,
                max=1.0,
                subtype="FACTOR",
                description="Opacity of the model's points drawn over the photo in the check "
                "image (0: the photo with the inlier markers only)",
            ),
            **{f.name: _prop(f) for f in ALL_FIELDS},
        },
    },
)


class CwlocRuntime(bpy.types.PropertyGroup):
    """State of the running localization (window manager: not saved, not in undo)."""

    running: bpy.props.BoolProperty()
    progress: bpy.props.FloatProperty(min=0.0, max=1.0, subtype="FACTOR")
    status: bpy.props.StringProperty()
    last_results: bpy.props.StringProperty(description="JSON of the last run's results")


class CWLOC_MT_presets(bpy.types.Menu):
    bl_label = "Saved presets"
    preset_subdir = PRESET_SUBDIR
    preset_operator = "script.execute_preset"
    draw = bpy.types.Menu.draw_preset


class CWLOC_OT_preset_add(AddPresetBase, bpy.types.Operator):
    """Save or remove a preset of the localization and index parameters"""

    bl_idname = "cwloc.preset_add"
    bl_label = "Add cwloc preset"
    preset_menu = "CWLOC_MT_presets"
    preset_subdir = PRESET_SUBDIR
    preset_defines = ["settings = bpy.context.scene.cwloc"]
    preset_values = [f"settings.{f.name}" for f in ALL_FIELDS]


class CWLOC_OT_apply_preset(bpy.types.Operator):
    """Set the localization parameters to a built-in preset (measured in the benchmark);
    the method and the index parameters stay"""

    bl_idname = "cwloc.apply_preset"
    bl_label = "Apply Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: bpy.props.EnumProperty(
        name="Preset",
        items=[(key, label, "") for key, label in PRESET_LABELS.items()],
        default="default",
    )

    def execute(self, context):
        settings = context.scene.cwloc
        set_params(settings, preset(self.preset, settings.method))
        return {"FINISHED"}


class CWLOC_OT_set_database(bpy.types.Operator):
    """Pick the COLMAP database.db of the model (needed to localize)"""

    bl_idname = "cwloc.set_database"
    bl_label = "Set Database"
    bl_options = {"REGISTER", "UNDO"}

    filepath: bpy.props.StringProperty(subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: bpy.props.StringProperty(default="*.db", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return roots.is_model_root(context.scene.cwloc.model_root)

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = str(Path(context.scene.cwloc.model_root[roots.SPARSE]) / "")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        path = Path(bpy.path.abspath(self.filepath))
        if not path.is_file():
            self.report({"ERROR"}, f"{path}: database not found")
            return {"CANCELLED"}
        context.scene.cwloc.model_root[roots.DATABASE] = str(path.resolve())
        return {"FINISHED"}


def current_preset(settings) -> str:
    """The built-in preset the settings equal (for the panel), or ''."""
    from .param_fields import localize_params

    current = localize_params(settings)
    for key in PRESET_LABELS:
        if current == preset(key, current.method):
            return key
    return ""


CLASSES = (
    CwlocSettings,
    CwlocRuntime,
    CWLOC_MT_presets,
    CWLOC_OT_preset_add,
    CWLOC_OT_apply_preset,
    CWLOC_OT_set_database,
)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.cwloc = bpy.props.PointerProperty(type=CwlocSettings)
    bpy.types.WindowManager.cwloc = bpy.props.PointerProperty(type=CwlocRuntime)


def unregister() -> None:
    del bpy.types.WindowManager.cwloc
    del bpy.types.Scene.cwloc
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
