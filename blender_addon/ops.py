"""Operators: fit the model to the active point cloud, train from selected meshes, add a sample.

Blender data is read into numpy arrays here and written back here; everything
in between is ``convert`` and the shapespace core (imported lazily).
"""
import json
import math
import os
import re
import traceback

import bpy
import numpy as np
from mathutils import Matrix
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from . import convert
from .props import FIT_SETTINGS, OPTION_SETTINGS, fit_annotations

ERROR_ATTRIBUTE = "fit_distance"
COLOR_ATTRIBUTE = "fit_error"
MATERIAL_NAME = "Shape Space error"
#: model frame (y up, z out of the face) -> Blender (z up, the face looks along -y)
MODEL_TO_BLENDER_ROTATION = (math.pi / 2, 0.0, 0.0)

_RUNNING_JOBS = set()


# ----------------------------------------------------------------------------
# Blender data -> arrays
# ----------------------------------------------------------------------------
def _abspath(path: str) -> str:
    if not path:
        return ""
    if path.startswith("//") and not bpy.data.filepath:
        raise convert.AddonError(f"{path}: a path relative to the .blend file needs a saved .blend; "
                                 f"save it or give an absolute path")
    return os.path.abspath(bpy.path.abspath(path))


def _model_file(text: str) -> str:
    """The panel's model (a file, or a bundled or stored model's name such as ict-local) -> its file."""
    if convert.is_model_name(text) and not os.path.isfile(bpy.path.abspath(text)):
        return convert.stored_model_file(text)
    return _abspath(text)


def _matrix(obj) -> np.ndarray:
    return np.array(obj.matrix_world, dtype=np.float64)


def fit_problem(obj) -> str:
    """Why ``obj`` cannot be fitted ("" when it can)."""
    if obj is None:
        return "Select a point cloud (a mesh or Point Cloud object) and make it active"
    if obj.type == "MESH":
        if len(obj.data.vertices) == 0:
            return f"'{obj.name}' has no vertices"
        return ""
    if obj.type == "POINTCLOUD":
        if len(obj.data.points) == 0:
            return f"'{obj.name}' has no points"
        return ""
    kind = obj.type.lower().replace("_", " ")
    return f"'{obj.name}' ({kind}) is not a point cloud: make a mesh or Point Cloud object active"


def object_points(obj, depsgraph) -> np.ndarray:
    """World coordinates (m, 3) of a mesh's vertices or a point cloud's points (after modifiers)."""
    ev = obj.evaluated_get(depsgraph) if depsgraph is not None else obj
    data = ev.data
    items = data.vertices if obj.type == "MESH" else data.points
    buf = np.empty(len(items) * 3, dtype=np.float32)
    items.foreach_get("co", buf)
    return convert.world_points(buf.reshape(-1, 3), _matrix(obj))


def _strip_suffix(name: str) -> str:
    return re.sub(r"\.\d{3}$", "", name)


def scan_landmarks(context, obj, points_world, model_names) -> dict:
    """Landmarks from the scan's vertex groups, else from ``lmk.<name>`` empties (children first)."""
    names = set(model_names)
    if obj.type == "MESH" and any(g.name in names for g in obj.vertex_groups):
        wanted = {g.index: g.name for g in obj.vertex_groups if g.name in names}
        groups = {}
        for v in obj.data.vertices:
            for g in v.groups:
                if g.group in wanted and g.weight > 0:
                    idx, w = groups.setdefault(wanted[g.group], ([], []))
                    idx.append(v.index)
                    w.append(g.weight)
        if len(obj.data.vertices) == len(points_world):   # modifiers kept the vertices
            found = convert.landmarks_from_groups(points_world, groups, names)
            if found:
                return found
    for candidates in (obj.children, context.scene.objects):
        empties = {}
        for o in candidates:
            if o.type == "EMPTY" and o.name.startswith(convert.LANDMARK_EMPTY_PREFIX):
                empties.setdefault(_strip_suffix(o.name), tuple(o.matrix_world.translation))
        found = convert.landmarks_from_empties(empties, names)
        if found:
            return found
    return {}


def mesh_arrays(obj, depsgraph, colours: bool = False):
    """World vertices (n, 3) and triangles (F, 3) of a mesh object (after modifiers).

    With ``colours`` also the scan's colour, from the same evaluated mesh (one
    conversion): a third item, (vertices, triangles, vertex colours or None,
    corner UVs or None, image or None), or None when the mesh has neither a
    colour attribute nor an image texture through a UV map.
    """
    ev = obj.evaluated_get(depsgraph)
    me = ev.to_mesh()
    try:
        verts = np.empty(len(me.vertices) * 3, dtype=np.float32)
        me.vertices.foreach_get("co", verts)
        me.calc_loop_triangles()
        tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
        me.loop_triangles.foreach_get("vertices", tris)
        found = _mesh_colours(obj, me) if colours else None
    finally:
        ev.to_mesh_clear()
    points, tris = convert.world_points(verts.reshape(-1, 3), _matrix(obj)), tris.reshape(-1, 3)
    if not colours:
        return points, tris
    return points, tris, None if found is None else (points, tris, *found)


def _mesh_colours(obj, me):
    """(vertex colours (n, 3) or None, corner UVs (F, 3, 2) or None, image (h, w, 3) or None) of an
    evaluated mesh with its loop triangles, or None when it has no colour."""
    if not len(me.polygons):
        return None
    n = len(me.vertices)
    loops = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("loops", loops)
    vcol = None
    attr = me.color_attributes.active_color
    if attr is not None and attr.domain in ("POINT", "CORNER"):
        c = np.empty(len(attr.data) * 4, dtype=np.float32)
        attr.data.foreach_get("color_srgb", c)
        c = c.reshape(-1, 4)[:, :3].astype(np.float64)
        if attr.domain == "CORNER":        # average the corners of each vertex
            lv = np.empty(len(me.loops), dtype=np.int64)
            me.loops.foreach_get("vertex_index", lv)
            acc = np.zeros((n, 3))
            np.add.at(acc, lv, c)
            cnt = np.bincount(lv, minlength=n)[:, None]
            c = acc / np.maximum(cnt, 1)
        vcol = c
    uvs = image = None
    if me.uv_layers.active is not None:
        img = _first_image(obj)
        if img is not None and img.size[0] > 0 and img.size[1] > 0:
            luv = np.empty(len(me.loops) * 2, dtype=np.float32)
            me.uv_layers.active.data.foreach_get("uv", luv)
            uvs = luv.reshape(-1, 2)[loops].reshape(-1, 3, 2).astype(np.float64)
            px = np.empty(img.size[0] * img.size[1] * img.channels, dtype=np.float32)
            img.pixels.foreach_get(px)
            image = px.reshape(img.size[1], img.size[0], img.channels)[::-1, :, :3].astype(np.float64)
    if vcol is None and image is None:
        return None
    return vcol, uvs, image


def _first_image(obj):
    """The image of the first Image Texture node in the object's materials, or None."""
    for slot in obj.material_slots:
        mat = slot.material
        if mat is None or not mat.use_nodes or mat.node_tree is None:
            continue
        for node in mat.node_tree.nodes:
            if node.type == "TEX_IMAGE" and node.image is not None:
                return node.image
    return None


def group_landmarks(obj, model_vertex_count) -> dict:
    """Vertex groups as model landmarks: name -> the vertex of largest weight."""
    if not obj.vertex_groups or len(obj.data.vertices) != model_vertex_count:
        return {}
    best = {}
    for v in obj.data.vertices:
        for g in v.groups:
            if g.weight > best.get(g.group, (-1.0, 0))[0]:
                best[g.group] = (g.weight, v.index)
    return {obj.vertex_groups[i].name: idx for i, (_, idx) in best.items()}


# ----------------------------------------------------------------------------
# arrays -> Blender data
# ----------------------------------------------------------------------------
def new_mesh(name: str, vertices_local, faces) -> bpy.types.Mesh:
    me = bpy.data.meshes.new(name)
    faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    me.vertices.add(len(vertices_local))
    me.vertices.foreach_set("co", np.asarray(vertices_local, dtype=np.float32).ravel())
    me.loops.add(faces.size)
    me.loops.foreach_set("vertex_index", faces.ravel())
    me.polygons.add(len(faces))
    me.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    me.update(calc_edges=True)
    return me


def error_material() -> bpy.types.Material:
    """A material showing the error colour attribute (Material Preview and renders)."""
    mat = bpy.data.materials.get(MATERIAL_NAME)
    if mat is not None:
        return mat
    mat, attr, _ = colour_node_material(MATERIAL_NAME, "ShaderNodeVertexColor")
    attr.layer_name = COLOR_ATTRIBUTE
    return mat


def colour_node_material(name: str, node_type: str):
    """A new material whose Principled BSDF takes its base colour from a new node of ``node_type``.

    Returns the material, the node and the BSDF (None if the default tree has none).
    """
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None)
    node = nodes.new(node_type)
    node.location = (-300, 300)
    if bsdf is not None:
        mat.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    return mat, node, bsdf


def show_attribute_colors(context) -> None:
    """Solid-mode 3D views show colour attributes (the fitted object's error colours)."""
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type == "VIEW_3D":
            for space in area.spaces:
                if space.type == "VIEW_3D" and space.shading.type == "SOLID":
                    space.shading.color_type = "VERTEX"


def add_shape_keys(obj, keys, matrix) -> None:
    if not keys:
        return
    obj.shape_key_add(name="Basis", from_mix=False)
    for name, world in keys:
        key = obj.shape_key_add(name=name, from_mix=False)
        key.data.foreach_set("co", convert.local_points(world, matrix).astype(np.float32).ravel())
        key.slider_min, key.slider_max = -3.0, 3.0


def create_fit_object(context, out: convert.FitOutput, scan_name: str, matrix, collection, model_path):
    """The fitted mesh "<scan>_fit" beside the scan, selected and active, with its figures."""
    name = f"{scan_name}_fit"
    local = convert.local_points(out.vertices, matrix)
    me = new_mesh(name, local, out.faces)
    dist = me.attributes.new(ERROR_ATTRIBUTE, "FLOAT", "POINT")
    dist.data.foreach_set("value", out.distances.astype(np.float32))
    col = me.color_attributes.new(COLOR_ATTRIBUTE, "BYTE_COLOR", "POINT")
    col.data.foreach_set("color_srgb", out.colors.astype(np.float32).ravel())
    me.color_attributes.active_color = col
    me.color_attributes.render_color_index = me.color_attributes.active_color_index
    me.materials.append(error_material())
    obj = bpy.data.objects.new(name, me)
    obj.matrix_world = Matrix(np.asarray(matrix, dtype=np.float64).tolist())
    collection.objects.link(obj)
    add_shape_keys(obj, out.shape_keys, matrix)
    for key, value in out.figures.items():
        obj[key] = value
    obj["fit_model"] = model_path
    obj["fit_scan"] = scan_name
    obj["fit_params"] = out.params.tolist()
    obj["fit_transform"] = out.transform_world.ravel().tolist()
    obj["fit_report"] = convert.figures_json(out)
    for o in context.view_layer.objects:
        if o.select_get():
            o.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    show_attribute_colors(context)
    return obj


HEAD_MATERIAL_PREFIX = "Shape Space head "


def apply_look(mat, look) -> None:
    """A head material's transparency and sides as the core's look says (:mod:`shapespace.head.eyes`):
    EEVEE's render method (BLENDED for smooth transparency, DITHERED for cut-outs and opaque),
    transparent shadows, backface culling off for double-sided cards."""
    mat.use_backface_culling = not look.double_sided
    if hasattr(mat, "surface_render_method"):              # Blender 4.2+ (EEVEE Next)
        mat.surface_render_method = "BLENDED" if look.alpha == "BLEND" else "DITHERED"
    elif hasattr(mat, "blend_method"):                      # before 4.2
        mat.blend_method = {"BLEND": "BLEND", "MASK": "CLIP"}.get(look.alpha, "OPAQUE")
    if look.alpha != "OPAQUE":
        if hasattr(mat, "use_transparent_shadow"):
            mat.use_transparent_shadow = True
        elif hasattr(mat, "shadow_method"):
            mat.shadow_method = "HASHED"
        if hasattr(mat, "alpha_threshold"):
            mat.alpha_threshold = 0.5


def head_material(name: str) -> bpy.types.Material:
    """The material of one head material name (reused when it exists): base colour, roughness and
    alpha as the core's look of it says."""
    from shapespace.head.eyes import look
    full = HEAD_MATERIAL_PREFIX + name
    mat = bpy.data.materials.get(full)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(full)
    lk = look(name)
    rgba = lk.colour
    mat.diffuse_color = rgba
    mat.use_nodes = True
    bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = rgba
        bsdf.inputs["Alpha"].default_value = rgba[3]
        bsdf.inputs["Roughness"].default_value = lk.roughness
    apply_look(mat, lk)
    return mat


def textured_material(name: str, pixels, material: str = "") -> bpy.types.Material:
    """A material showing a texture (``pixels``: (h, w, 3 or 4) uint8, row 0 at the top), packed
    into the .blend so that it travels with it; an alpha channel drives the BSDF's alpha (the lashes,
    the eye occlusion) with the look of head material ``material``."""
    from shapespace.head.eyes import look
    h, w = pixels.shape[:2]
    has_alpha = pixels.ndim == 3 and pixels.shape[2] == 4
    img = bpy.data.images.new(name, width=w, height=h, alpha=has_alpha)
    rgba = np.ones((h, w, 4), dtype=np.float32)
    rgba[:, :, :pixels.shape[2]] = pixels[::-1].astype(np.float32) / 255.0      # Blender's rows start at the bottom
    img.pixels.foreach_set(rgba.ravel())
    img.pack()
    mat, tex, bsdf = colour_node_material(name, "ShaderNodeTexImage")
    tex.image = img
    lk = look(material, textured=True)
    if bsdf is not None:
        bsdf.inputs["Roughness"].default_value = lk.roughness
        if has_alpha:
            mat.node_tree.links.new(tex.outputs["Alpha"], bsdf.inputs["Alpha"])
    apply_look(mat, lk)
    return mat


def new_polygon_mesh(name: str, vertices_local, sizes, loop_vertices) -> bpy.types.Mesh:
    """A mesh of polygons of any size (``sizes`` corners each, ``loop_vertices`` flattened)."""
    me = bpy.data.meshes.new(name)
    sizes = np.asarray(sizes, dtype=np.int32)
    me.vertices.add(len(vertices_local))
    me.vertices.foreach_set("co", np.asarray(vertices_local, dtype=np.float32).ravel())
    me.loops.add(int(sizes.sum()))
    me.loops.foreach_set("vertex_index", np.asarray(loop_vertices, dtype=np.int32))
    me.polygons.add(len(sizes))
    me.polygons.foreach_set("loop_start", np.concatenate([[0], np.cumsum(sizes[:-1])]).astype(np.int32))
    me.update(calc_edges=True)
    return me


def create_head_object(context, head: convert.HeadOutput, scan_name: str, matrix, collection):
    """The whole head "<scan>_head": quads, a UV map, a material slot per head material, a vertex
    group per part, the expressions (0 to 1) and, for a global model, the components as shape keys."""
    name = f"{scan_name}_head"
    me = new_polygon_mesh(name, convert.local_points(head.vertices, matrix), head.polygon_sizes,
                          head.polygon_vertices)
    uv = me.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", head.loop_uvs.astype(np.float32).ravel())
    for mname in head.material_names:
        if mname in head.textures:
            me.materials.append(textured_material(f"{name} {mname}", head.textures[mname], mname))
        else:
            me.materials.append(head_material(mname))
    me.polygons.foreach_set("material_index", head.polygon_material.astype(np.int32))
    me.polygons.foreach_set("use_smooth", np.ones(len(head.polygon_sizes), dtype=bool))
    me.update()
    obj = bpy.data.objects.new(name, me)
    obj.matrix_world = Matrix(np.asarray(matrix, dtype=np.float64).tolist())
    collection.objects.link(obj)
    for part, (a, b) in head.parts.items():
        obj.vertex_groups.new(name=part).add(list(range(int(a), int(b))), 1.0, "REPLACE")
    if head.shape_keys:
        obj.shape_key_add(name="Basis", from_mix=False)
        for key_name, world, lo, hi in head.shape_keys:
            key = obj.shape_key_add(name=key_name, from_mix=False)
            key.data.foreach_set("co", convert.local_points(world, matrix).astype(np.float32).ravel())
            key.slider_min, key.slider_max = lo, hi
            key.value = float(head.weights.get(key_name, 0.0))       # the scan's expression (issue 30)
    obj["fit_scan"] = scan_name
    obj["head_info"] = json.dumps(head.info)
    obj["expression_weights"] = json.dumps(head.weights)        # the fitted expression (the keys' values)
    return obj


def remember_fit(settings, obj, out: convert.FitOutput) -> None:
    f = out.figures
    settings.last_object = obj.name
    settings.last_median = f["fit_median_mm"]
    settings.last_max = f["fit_max_mm"]
    settings.last_coverage = f["fit_coverage"]
    settings.last_time = f["fit_time_s"]
    settings.last_alignment = f["fit_alignment"]
    settings.last_units = f["fit_units"]
    settings.last_units_inferred = f["fit_units_inferred"]
    settings.last_quality = f["fit_quality"]
    for i, (_, rgb) in enumerate(convert.legend(settings.error_range)):
        setattr(settings, f"legend{i}", rgb)


def refresh_model_info(settings, path: str) -> None:
    """Fill the panel's model description (or the reason it cannot be read)."""
    try:
        settings.model_info = convert.model_info_line(convert.model_info(_model_file(path)))
    except Exception as exc:        # shown in the panel, never raised from a draw or update
        settings.model_info = f"cannot read: {_one_line(exc)}"
    settings.model_info_path = path


def _one_line(exc) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _user_error(exc) -> bool:
    if isinstance(exc, convert.AddonError):
        return True
    try:
        import shapespace
    except ImportError:
        return False
    return isinstance(exc, shapespace.ShapespaceError)


def report_exception(op, exc, what: str) -> None:
    """One line through ``op.report``; unexpected errors also print their traceback."""
    if isinstance(exc, ImportError) and "shapespace" in str(exc):
        op.report({"ERROR"}, f"{what}: the shapespace package is not available ({_one_line(exc)})")
        return
    if not _user_error(exc):
        traceback.print_exception(type(exc), exc, exc.__traceback__)
        op.report({"ERROR"}, f"{what}: {type(exc).__name__}: {_one_line(exc)}")
        return
    op.report({"ERROR"}, f"{what}: {_one_line(exc)}")


# ----------------------------------------------------------------------------
# operators
# ----------------------------------------------------------------------------
class SHAPESPACE_OT_fit_model(bpy.types.Operator):
    """Fit the shape model to the active point cloud: a new mesh "<name>_fit" with per-vertex distances"""

    bl_idname = "shapespace.fit_model"
    bl_label = "Fit Model"
    bl_options = {"REGISTER", "UNDO"}
    __annotations__ = fit_annotations(operator=True)

    @classmethod
    def poll(cls, context):
        problem = fit_problem(context.active_object)
        if not problem and context.mode != "OBJECT":
            problem = "Switch to Object Mode"
        if problem:
            cls.poll_message_set(problem)
            return False
        return True

    def settings(self, context) -> dict:
        """The scene's settings, overridden by the operator properties that were given."""
        scene = context.scene.shapespace
        return {name: getattr(self, name) if self.properties.is_property_set(name) else getattr(scene, name)
                for name in FIT_SETTINGS}

    def _prepare(self, context):
        obj = context.active_object
        problem = fit_problem(obj)
        if problem:
            raise convert.AddonError(problem)
        convert.check_matrix(obj.matrix_world, obj.name)
        s = self.settings(context)
        if not s["model_path"]:
            raise convert.AddonError("no model file: choose one in the Shape Space panel "
                                     "(or pass model_path)")
        model_path = _model_file(s["model_path"])
        model = convert.load_model(model_path)
        depsgraph = context.evaluated_depsgraph_get()
        head = bool(s["head"]) and model.head_ is not None
        colours = None
        if obj.type == "MESH" and len(obj.data.polygons):
            # a mesh is fitted as a surface (its triangles sampled), like a mesh file on the command
            # line; its colours for the head's texture come from the same evaluated mesh
            if head:
                points, triangles, colours = mesh_arrays(obj, depsgraph, colours=True)
            else:
                points, triangles = mesh_arrays(obj, depsgraph)
        else:
            points, triangles = object_points(obj, depsgraph), None
        landmarks = {}
        if s["alignment"] in ("LANDMARKS_OR_AUTO", "LANDMARKS"):
            landmarks = scan_landmarks(context, obj, points, model.landmarks_)
        if self.properties.is_property_set("head") and self.head and model.head_ is None:
            raise convert.AddonError(f"head: {os.path.basename(model_path)} has no head asset (train it from an "
                                     "ICT-FaceKit head source) - untick 'Whole head'")
        # the core's options as the panel has them (tau, box, ...); the head only where the model has one
        kwargs = dict({name: s[name] for name in OPTION_SETTINGS}, head=head,
                      alignment=s["alignment"], landmarks=landmarks, units=s["units"],
                      scale_length=context.scene.unit_settings.scale_length,
                      shape_keys=s["shape_keys"], error_range_mm=s["error_range"],
                      triangles=triangles, name=f"'{obj.name}'", colours=colours)
        collection = obj.users_collection[0] if obj.users_collection else context.scene.collection
        coll_name = None if collection == context.scene.collection else collection.name
        self._scan = (obj.name, _matrix(obj), coll_name, model_path)
        return model, points, kwargs

    def _finish(self, context, out):
        # the scan may have been changed while a modal fit ran: only names and copies are kept
        scan_name, matrix, coll_name, model_path = self._scan
        collection = bpy.data.collections.get(coll_name) if coll_name else None
        collection = collection or context.scene.collection
        head_obj = None
        if out.head is not None:
            head_obj = create_head_object(context, out.head, scan_name, matrix, collection)
        obj = create_fit_object(context, out, scan_name, matrix, collection, model_path)
        if head_obj is not None:
            obj["fit_head_object"] = head_obj.name
        settings = context.scene.shapespace
        remember_fit(settings, obj, out)
        if settings.model_path and _model_file(settings.model_path) == model_path:
            refresh_model_info(settings, settings.model_path)      # cached: the model was just used
        f = out.figures
        text = convert.number_text
        self.report({"INFO"}, f"{obj.name}: median {text(f['fit_median_mm'])}, max {text(f['fit_max_mm'])}, "
                              f"{f['fit_time_s']:.1f} s, alignment {f['fit_alignment']}, units {f['fit_units']}"
                              + (f"; head {head_obj.name}" if head_obj is not None else ""))
        if not f["fit_quality_ok"]:
            self.report({"WARNING"}, f"{obj.name}: {f['fit_quality']}")

    def _rename(self, exc, name):
        """The core names array scans "<array>": name the object instead."""
        if str(exc).startswith("<array>"):
            return type(exc)(str(exc).replace("<array>", f"'{name}'", 1))
        return exc

    def execute(self, context):
        """Synchronous fit (scripts, redo, background mode)."""
        wm = context.window_manager
        name = getattr(context.active_object, "name", "")
        try:
            model, points, kwargs = self._prepare(context)
            wm.progress_begin(0, 100)
            try:
                out = convert.fit_points(
                    model, points,
                    progress=lambda stage, done, total: wm.progress_update(int(100 * done / max(total, 1))),
                    **kwargs)
            finally:
                wm.progress_end()
        except Exception as exc:
            report_exception(self, self._rename(exc, name), "Fit")
            return {"CANCELLED"}
        self._finish(context, out)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)     # no event loop: timers and modal handlers never run
        return self.start_modal(context)

    def start_modal(self, context):
        """Start the fit in a worker thread; ``modal`` polls it on a timer, Esc cancels it."""
        name = getattr(context.active_object, "name", "")
        try:
            model, points, kwargs = self._prepare(context)
        except Exception as exc:
            report_exception(self, self._rename(exc, name), "Fit")
            return {"CANCELLED"}
        self._name = name
        self._job = convert.FitJob(model, points, **kwargs).start()
        _RUNNING_JOBS.add(self._job)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        self._status(context, "Shape Space: fitting (Esc to cancel)")
        return {"RUNNING_MODAL"}

    def _status(self, context, text):
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(text)

    def _cleanup(self, context):
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self._status(context, None)
        _RUNNING_JOBS.discard(self._job)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            self._cleanup(context)
            self.report({"WARNING"}, "Fit cancelled")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if not job.poll():
            stage, done, total = job.progress
            context.window_manager.progress_update(int(100 * job.fraction()))
            self._status(context, f"Shape Space: fitting, {stage} {done}/{total} (Esc to cancel)")
            return {"RUNNING_MODAL"}
        self._cleanup(context)
        if job.error is not None:
            report_exception(self, self._rename(job.error, self._name), "Fit")
            return {"CANCELLED"}
        self._finish(context, job.output)
        return {"FINISHED"}

    def cancel(self, context):
        self._job.cancel()
        self._cleanup(context)


class SHAPESPACE_OT_read_model(bpy.types.Operator):
    """Read the model file and show what it is (kind, vertices, components, units)"""

    bl_idname = "shapespace.read_model"
    bl_label = "Read Model"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if not context.scene.shapespace.model_path:
            cls.poll_message_set("Choose a model file first")
            return False
        return True

    def execute(self, context):
        s = context.scene.shapespace
        refresh_model_info(s, s.model_path)
        if s.model_info.startswith("cannot read"):
            self.report({"ERROR"}, s.model_info)
            return {"CANCELLED"}
        self.report({"INFO"}, s.model_info)
        return {"FINISHED"}


class SHAPESPACE_OT_train_from_selected(bpy.types.Operator):
    """Train a shape model from the selected meshes (identical topology, vertex i corresponding)"""

    bl_idname = "shapespace.train_from_selected"
    bl_label = "Train from Selected"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="Save as", description="Model file to write (default: the panel's)",
                             subtype="FILE_PATH", default="", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        if context.mode != "OBJECT":
            cls.poll_message_set("Switch to Object Mode")
            return False
        meshes = [o for o in context.selected_objects if o.type == "MESH"]
        if len(meshes) < 2:
            cls.poll_message_set("Select at least 2 meshes with identical topology")
            return False
        return True

    def execute(self, context):
        s = context.scene.shapespace
        objs = sorted((o for o in context.selected_objects if o.type == "MESH"), key=lambda o: o.name)
        active = context.active_object if context.active_object in objs else objs[0]
        try:
            path = _abspath(self.filepath or s.train_output)
            if not path:
                raise convert.AddonError("no output file: set 'Save as'")
            depsgraph = context.evaluated_depsgraph_get()
            arrays = [mesh_arrays(o, depsgraph) for o in objs]
            convert.check_same_topology([o.name for o in objs], [len(v) for v, _ in arrays],
                                        [t for _, t in arrays])
            shapes = np.stack([v for v, _ in arrays])
            model = convert.train(shapes, arrays[0][1], group_landmarks(active, shapes.shape[1]),
                                  [o.name for o in objs], kind=s.train_kind, components=s.train_components,
                                  levels=s.train_levels, units=s.units,
                                  scale_length=context.scene.unit_settings.scale_length)
            os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
            from shapespace import save_model
            save_model(model, path)
        except Exception as exc:
            report_exception(self, exc, "Train")
            return {"CANCELLED"}
        s.model_path = path
        refresh_model_info(s, path)
        self.report({"INFO"}, f"Trained a {model.kind} model from {len(objs)} meshes "
                              f"({model.n_params} parameters): {path}")
        return {"FINISHED"}


class SHAPESPACE_OT_add_sample(bpy.types.Operator):
    """Add the model's mean face or a random face as a new mesh object"""

    bl_idname = "shapespace.add_sample"
    bl_label = "Add Sample"
    bl_options = {"REGISTER", "UNDO"}

    kind: EnumProperty(name="Face", items=(("MEAN", "Mean", "The model's mean face"),
                                           ("RANDOM", "Random", "Parameters drawn from the model's distribution")),
                       default="MEAN")
    seed: IntProperty(name="Seed", description="Random face: seed (default: the panel's)", default=0, min=0,
                      options={"SKIP_SAVE"})
    sigma: FloatProperty(name="Sigma", description="Random face: scale of the standard deviations "
                         "(default: the panel's)", default=1.0, min=0.0, options={"SKIP_SAVE"})
    model_path: StringProperty(name="Model", description="Model file (default: the panel's)",
                               subtype="FILE_PATH", default="", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        if context.mode != "OBJECT":
            cls.poll_message_set("Switch to Object Mode")
            return False
        return True

    def execute(self, context):
        s = context.scene.shapespace
        seed = self.seed if self.properties.is_property_set("seed") else s.sample_seed
        sigma = self.sigma if self.properties.is_property_set("sigma") else s.sample_sigma
        try:
            path = _model_file(self.model_path or s.model_path)
            if not path:
                raise convert.AddonError("no model file: choose one in the Shape Space panel")
            model = convert.load_model(path)
            verts = convert.sample_vertices(model, self.kind == "RANDOM", seed, sigma)
            k = convert.model_to_world_factor(model.units_, s.units, context.scene.unit_settings.scale_length,
                                              s.last_units)
        except Exception as exc:
            report_exception(self, exc, "Add sample")
            return {"CANCELLED"}
        stem = os.path.splitext(os.path.basename(path))[0]
        name = f"{stem}_mean" if self.kind == "MEAN" else f"{stem}_sample{seed}"
        me = new_mesh(name, verts * k, model.faces_)
        obj = bpy.data.objects.new(name, me)
        obj.location = context.scene.cursor.location
        obj.rotation_euler = MODEL_TO_BLENDER_ROTATION
        context.collection.objects.link(obj)
        for lm, idx in model.landmarks_.items():
            if not lm.isdigit():
                obj.vertex_groups.new(name=lm).add([int(idx)], 1.0, "REPLACE")
        if model.kind == "pca" and s.shape_keys > 0:
            base = verts * k
            keys = [(f"PC{i + 1:02d}", base + model.std_[i] * model.components_[i] * k)
                    for i in range(min(s.shape_keys, model.n_params))]
            add_shape_keys(obj, keys, np.eye(4))
        for o in context.view_layer.objects:
            if o.select_get():
                o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Added {name} ({model.n_vertices} vertices)")
        return {"FINISHED"}


def cancel_running_jobs() -> None:
    """Stop fits still running (the add-on is being disabled)."""
    for job in list(_RUNNING_JOBS):
        job.cancel()
    _RUNNING_JOBS.clear()


CLASSES = (SHAPESPACE_OT_fit_model, SHAPESPACE_OT_read_model, SHAPESPACE_OT_train_from_selected,
           SHAPESPACE_OT_add_sample)
