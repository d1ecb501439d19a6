"""The 3D view's N-panel tab "cwloc": model, parameters (the chosen method's only, in
collapsible groups), photos and files, results with the check image."""

from __future__ import annotations

import os

import bpy
import bpy.utils.previews

from cwloc.params import GROUPS, METHOD, PRESET_LABELS

from . import roots, storage
from .localize_op import CHECK_IMAGE, places
from .param_fields import visible_fields
from .props import CWLOC_MT_presets, current_preset

MAX_LISTED = 30
THUMBNAIL_SCALE = 12.0
_previews = None  # bpy.utils.previews collection of the check images


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "cwloc"


class CWLOC_PT_main(_Panel, bpy.types.Panel):
    bl_label = "cwloc"

    def draw(self, context):
        layout, settings = self.layout, context.scene.cwloc
        runtime = context.window_manager.cwloc
        layout.operator("cwloc.import_model", icon="IMPORT")
        layout.prop(settings, "model_root")
        root = settings.model_root
        if roots.is_model_root(root):
            col = layout.column(align=True)
            col.label(text=f"Sparse: {root[roots.SPARSE]}")
            row = col.row(align=True)
            row.prop(root, f'["{roots.DATABASE}"]', text="Database")
            row.operator("cwloc.set_database", text="", icon="FILEBROWSER")
            if not root[roots.DATABASE]:
                col.label(text="View only: localizing needs the database", icon="ERROR")
        layout.prop(settings, "intrinsics_file")
        row = layout.row(align=True)
        row.scale_y = 1.4
        row.operator("cwloc.localize", icon="CAMERA_DATA")
        row.operator("cwloc.localize_clip", icon="SEQUENCE")
        if runtime.running or runtime.status:
            layout.progress(factor=runtime.progress, text=runtime.status or "…")
        layout.operator("cwloc.set_scene_camera", icon="OUTLINER_OB_CAMERA")


class CWLOC_PT_params(_Panel, bpy.types.Panel):
    bl_label = "Parameters"
    bl_parent_id = "CWLOC_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw_header_preset(self, context):
        row = self.layout.row(align=True)
        row.menu(CWLOC_MT_presets.__name__, text=CWLOC_MT_presets.bl_label)
        row.operator("cwloc.preset_add", text="", icon="ADD")
        row.operator("cwloc.preset_add", text="", icon="REMOVE").remove_active = True

    def draw(self, context):
        layout, settings = self.layout, context.scene.cwloc
        row = layout.row(align=True)
        chosen = current_preset(settings)
        for key, label in PRESET_LABELS.items():
            op = row.operator("cwloc.apply_preset", text=label, depress=key == chosen)
            op.preset = key
        layout.use_property_split = True
        draw_fields(layout, settings, METHOD)


def draw_fields(layout, settings, group: str) -> None:
    """The parameters of ``group`` that the scene's method uses, labelled."""
    col = layout.column()
    for field in visible_fields(settings.method, group):
        col.prop(settings, field.name)


def _group_panel(group: str) -> type:
    """A collapsible sub-panel of the parameters of one group (hidden when the method uses
    none of them)."""

    def poll(cls, context):
        return bool(visible_fields(context.scene.cwloc.method, group))

    def draw(self, context):
        self.layout.use_property_split = True
        draw_fields(self.layout, context.scene.cwloc, group)

    slug = group.lower().replace(" ", "_")
    return type(
        f"CWLOC_PT_params_{slug}",
        (_Panel, bpy.types.Panel),
        {
            "bl_label": group,
            "bl_parent_id": "CWLOC_PT_params",
            "bl_options": {"DEFAULT_CLOSED"},
            "poll": classmethod(poll),
            "draw": draw,
        },
    )


GROUP_PANELS = tuple(_group_panel(g) for g in GROUPS if g != METHOD)


class CWLOC_PT_files(_Panel, bpy.types.Panel):
    bl_label = "Photos and Files"
    bl_parent_id = "CWLOC_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout, settings = self.layout, context.scene.cwloc
        layout.use_property_split = True
        col = layout.column(heading="Photos")
        col.prop(settings, "pack_photos")
        col.prop(settings, "relative_paths")
        col = layout.column(heading="Check")
        col.prop(settings, "check_image")
        sub = col.column()
        sub.active = settings.check_image
        sub.prop(settings, "check_blend")
        layout.prop(settings, "cache_dir")
        layout.prop(settings, "image_dir")
        draw_storage(layout)


def draw_storage(layout) -> None:
    """The storage folder, its size and the Clear Cache button (panel and preferences)."""
    root = storage.root()
    col = layout.column(align=True)
    col.label(text=f"Storage: {root}")
    size = storage.human_size(storage.folder_size(root))
    col.operator("cwloc.clear_cache", text=f"Clear Cache ({size})", icon="TRASH")


class CWLOC_PT_results(_Panel, bpy.types.Panel):
    bl_label = "Localized cameras"
    bl_parent_id = "CWLOC_PT_main"

    @classmethod
    def poll(cls, context):
        return roots.is_model_root(context.scene.cwloc.model_root)

    def draw(self, context):
        root = context.scene.cwloc.model_root
        cams, ambiguous = roots.localized_cameras(root), roots.ambiguous_photos(root)
        if not cams and not ambiguous:
            self.layout.label(text="None yet")
        for coll, candidates in ambiguous:
            box = self.layout.box()
            photo = os.path.basename(coll[roots.AMBIGUOUS])
            box.label(text=f"{photo}: ambiguous: {places(len(candidates))}", icon="ERROR")
            for cam in candidates:
                row = box.row()
                icon = "RADIOBUT_ON" if cam == context.scene.camera else "RADIOBUT_OFF"
                row.operator("cwloc.set_scene_camera", text=cam.name, icon=icon).camera = cam.name
                row.label(text=f"{cam['cwloc_num_inliers']} inliers, "
                          f"{cam.get('cwloc_evidence', '?')}")  # fmt: skip
                op = row.operator("cwloc.keep_candidate", text="Keep", icon="CHECKMARK")
                op.camera = cam.name
        for cam in cams[-MAX_LISTED:]:
            box = self.layout.box()
            row = box.row()
            icon = "RADIOBUT_ON" if cam == context.scene.camera else "RADIOBUT_OFF"
            row.operator("cwloc.set_scene_camera", text=cam.name, icon=icon).camera = cam.name
            row.label(
                text=f"{cam['cwloc_num_inliers']} inliers, "
                f"{cam['cwloc_mean_reprojection_error']:.2f} px"
            )
            if cam == context.active_object:
                col = box.column(align=True)
                col.label(text=f"Method {cam['cwloc_method']}, focal {cam['cwloc_focal_source']}")
                for stage, seconds in cam["cwloc_timings"].items():
                    col.label(text=f"{stage}: {seconds:.3f} s")
                for i, label in enumerate(cam.get("cwloc_passes", [])):
                    col.label(text=f"SIFT pass {i + 1}: {label}")
                if cam.get("cwloc_refinement"):
                    col.label(text=f"Full resolution: {cam['cwloc_refinement']}")
                draw_check_image(box, cam)


def draw_check_image(layout, cam: bpy.types.Object) -> None:
    """The camera's check image as a thumbnail (loaded once per file)."""
    path = cam.get(CHECK_IMAGE, "")
    if not path or not os.path.isfile(path) or _previews is None:
        return
    key = f"{path}|{os.path.getmtime(path)}"
    preview = _previews.get(key) or _previews.load(key, path, "IMAGE")
    layout.template_icon(icon_value=preview.icon_id, scale=THUMBNAIL_SCALE)


CLASSES = (CWLOC_PT_main, CWLOC_PT_params, *GROUP_PANELS, CWLOC_PT_files, CWLOC_PT_results)
_register, _unregister = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    global _previews
    _previews = bpy.utils.previews.new()
    _register()


def unregister() -> None:
    global _previews
    _unregister()
    bpy.utils.previews.remove(_previews)
    _previews = None
