"""The "Shape Space" tab of the 3D Viewport sidebar."""
import bpy


class VIEW3D_PT_shapespace(bpy.types.Panel):
    bl_idname = "VIEW3D_PT_shapespace"
    bl_label = "Shape Space"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Shape Space"

    def draw(self, context):
        s = context.scene.shapespace
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        row = layout.row(align=True)
        row.prop(s, "model_path")
        row.prop(s, "stored_model", text="")
        row.operator("shapespace.read_model", text="", icon="FILE_REFRESH")
        box = layout.box()
        if not s.model_path:
            box.label(text="No model: choose a .npz model file", icon="INFO")
        elif s.model_info_path != s.model_path or not s.model_info:
            box.label(text="Model not read yet: press the refresh button", icon="INFO")
        else:
            icon = "ERROR" if s.model_info.startswith("cannot read") else "MESH_DATA"
            box.label(text=s.model_info, icon=icon)

        col = layout.column(heading="Fit")
        col.prop(s, "alignment")
        col.prop(s, "units")
        col.prop(s, "tau")
        col.prop(s, "box")
        wavelet = "wavelet" in s.model_info
        sub = col.column()
        sub.active = wavelet or not s.model_info
        sub.prop(s, "max_level")
        sub.prop(s, "samples")
        sub = col.column()
        sub.active = not wavelet
        sub.prop(s, "shape_keys")
        col.prop(s, "error_range")
        sub = col.column()
        sub.active = "head" in s.model_info or not s.model_info
        sub.prop(s, "head")
        sub.prop(s, "arkit")
        layout.operator("shapespace.fit_model", icon="MOD_SHRINKWRAP")

        if s.last_object:
            box = layout.box()
            poor = s.last_quality.startswith("poor")
            box.label(text=f"Last fit: {s.last_object}", icon="ERROR" if poor else "CHECKMARK")
            if poor:            # the verdict, one reason a line
                for reason in s.last_quality[len("poor fit: "):].split("; "):
                    box.label(text=reason)
            grid = box.grid_flow(columns=2, even_columns=False)
            for label, value in (("Quality", "poor" if poor else "ok"),
                                 ("Median", f"{s.last_median:.2f} mm"), ("Max", f"{s.last_max:.2f} mm"),
                                 ("Coverage", f"{100 * s.last_coverage:.0f} % within tau"),
                                 ("Time", f"{s.last_time:.1f} s"), ("Alignment", s.last_alignment),
                                 ("Units", s.last_units + (" (detected)" if s.last_units_inferred else ""))):
                grid.label(text=label)
                grid.label(text=value)
            row = box.row(align=True)
            for i in range(5):
                cell = row.column(align=True)
                cell.prop(s, f"legend{i}", text="")
                cell.label(text=f"{s.error_range * i / 4:.3g}")
            box.label(text="Error colours in mm (full red and above: the colour range)")


class VIEW3D_PT_shapespace_train(bpy.types.Panel):
    bl_idname = "VIEW3D_PT_shapespace_train"
    bl_label = "Train and Sample"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Shape Space"
    bl_parent_id = "VIEW3D_PT_shapespace"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = context.scene.shapespace
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        layout.prop(s, "train_kind")
        if s.train_kind == "PCA":
            layout.prop(s, "train_components")
        else:
            layout.prop(s, "train_levels")
        layout.prop(s, "train_output")
        layout.operator("shapespace.train_from_selected", icon="OUTLINER_OB_GROUP_INSTANCE")
        layout.separator()
        layout.prop(s, "sample_seed")
        layout.prop(s, "sample_sigma")
        row = layout.row(align=True)
        row.operator("shapespace.add_sample", text="Add Mean").kind = "MEAN"
        row.operator("shapespace.add_sample", text="Add Random").kind = "RANDOM"


CLASSES = (VIEW3D_PT_shapespace, VIEW3D_PT_shapespace_train)
