"""Run inside a bpy interpreter by tests/test_blender_addon.py: one process checks the whole add-on.

    python check_addon.py CONFIG.json

CONFIG: {"zip", "pca", "wavelet", "scan", "landmarks", "out"}. The script
installs the extension zip, exercises the operators and writes the facts it
observed to ``out/facts.json`` (the test asserts them). It disables the
extension before it ends (a bpy process with registered classes never exits).
"""
import bpy  # first: importing other binary modules before bpy can break it

import json
import math
import sys
import time
import traceback
from pathlib import Path

import numpy as np

cfg = json.loads(Path(sys.argv[1]).read_text())
out = Path(cfg["out"])
facts = {}
C = bpy.context


def world_vertices(obj):
    me = obj.data
    items = me.vertices if obj.type == "MESH" else me.points
    co = np.empty(len(items) * 3, dtype=np.float32)
    items.foreach_get("co", co)
    m = np.array(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]


def attribute(obj, name):
    a = obj.data.attributes[name]
    v = np.empty(len(a.data), dtype=np.float32)
    a.data.foreach_get("value", v)
    return v.astype(np.float64)


def select_only(*objs):
    for o in C.view_layer.objects:
        o.select_set(False)
    for o in objs:
        o.select_set(True)
    C.view_layer.objects.active = objs[0] if objs else None


def refused(**kwargs):
    """The fit operator's error (RuntimeError text) or None when it ran."""
    n = len(bpy.data.objects)
    try:
        bpy.ops.shapespace.fit_model(**kwargs)
    except RuntimeError as exc:
        return {"message": str(exc).strip(), "objects_unchanged": len(bpy.data.objects) == n}
    return None


ICONS = set(bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys())


class FakeLayout:
    """Stands in for UILayout (no windows headless): checks the names a panel's draw uses."""

    def __init__(self, log):
        self.log = log

    def _icon(self, kw):
        if "icon" in kw and kw["icon"] not in ICONS:
            self.log.append(f"unknown icon {kw['icon']}")

    def prop(self, data, name, **kw):
        if not hasattr(data, name):
            self.log.append(f"no property {name}")
        self._icon(kw)

    def operator(self, idname, **kw):
        self._icon(kw)
        cat, name = idname.split(".")
        if not hasattr(bpy.types, f"{cat.upper()}_OT_{name}"):
            self.log.append(f"no operator {idname}")
        return type("Props", (), {})()

    def label(self, **kw):
        self._icon(kw)
        self.log.append("label: " + kw.get("text", ""))

    def separator(self, **kw):
        pass

    def box(self, **kw):
        return FakeLayout(self.log)

    row = column = grid_flow = split = box


def draw_panels():
    log = []
    for name in ("VIEW3D_PT_shapespace", "VIEW3D_PT_shapespace_train"):
        getattr(bpy.types, name).draw(type("Panel", (), {"layout": FakeLayout(log)})(), C)
    return log


class FakeWindowManager:
    """The window manager calls of the modal fit (headless Blender has no event loop)."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):        # progress_begin/update/end, event_timer_add/remove, modal_handler_add
        return lambda *a, **k: self.calls.append(name) or name


def modal_fit(esc=False, **overrides):
    """Drive the operator's modal path by hand: start_modal, then TIMER (or ESC) events until it ends."""
    cls = bpy.types.SHAPESPACE_OT_fit_model
    reports = []
    attrs = {name: cls.__dict__[name] for name in ("start_modal", "modal", "cancel", "_cleanup", "_status",
                                                   "_finish", "_rename", "_prepare", "settings")}
    attrs.update(report=lambda self, kind, msg: reports.append((sorted(kind)[0], msg)),
                 properties=type("P", (), {"is_property_set": staticmethod(lambda n: n in overrides)})(),
                 **overrides)
    op = type("ModalFit", (), attrs)()
    wm = FakeWindowManager()
    ctx = type("Ctx", (), dict(window_manager=wm, workspace=None, screen=None, window=object(), scene=C.scene,
                               view_layer=C.view_layer, active_object=C.active_object,
                               evaluated_depsgraph_get=staticmethod(C.evaluated_depsgraph_get)))()
    before = set(bpy.data.objects)
    states = [sorted(op.start_modal(ctx))[0]]
    t0 = time.perf_counter()
    while states[-1] == "RUNNING_MODAL" and time.perf_counter() - t0 < 120:
        time.sleep(0.05)
        event = type("E", (), {"type": "ESC" if esc else "TIMER", "value": "PRESS"})()
        states.append(sorted(op.modal(ctx, event))[0])
    op._job.join(60)
    new = [o.name for o in bpy.data.objects if o not in before]
    return {"first": states[0], "last": states[-1], "polls": len(states), "new_objects": new,
            "reports": reports, "thread_done": not op._job._thread.is_alive(),
            "cancel_set": op._job.cancel_event.is_set(), "wm": sorted(set(wm.calls))}


def main():
    # ---- install the built zip, enabled -----------------------------------------
    t = time.perf_counter()
    bpy.ops.extensions.package_install_files(filepath=cfg["zip"], repo="user_default", enable_on_install=True)
    facts["install_seconds"] = time.perf_counter() - t
    import addon_utils
    facts["enabled"] = [m.__name__ for m in addon_utils.modules()
                        if m.__name__.endswith(".shapespace") and addon_utils.check(m.__name__)[1]]
    facts["bpy_version"] = list(bpy.app.version)
    facts["operators"] = [name for name in ("fit_model", "read_model", "train_from_selected", "add_sample")
                          if hasattr(bpy.types, f"SHAPESPACE_OT_{name}")]
    facts["panels"] = [n for n in ("VIEW3D_PT_shapespace", "VIEW3D_PT_shapespace_train") if hasattr(bpy.types, n)]
    s = C.scene.shapespace
    facts["scene_settings"] = sorted(k for k in ("model_path", "alignment", "tau", "box", "max_level", "samples")
                                     if hasattr(s, k))
    import shapespace       # the core (the extension's wheel, or the interpreter's own)
    facts["core_from"] = shapespace.__file__
    facts["panel_before"] = draw_panels()

    # ---- an imported scan, moved and rotated --------------------------------------
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    bpy.ops.wm.ply_import(filepath=cfg["scan"])
    scan = C.active_object
    scan.location = (120.0, -40.0, 15.0)
    scan.rotation_euler = (math.radians(90), 0.0, math.radians(25))
    C.view_layer.update()
    pts = world_vertices(scan)
    s.model_path = cfg["pca"]
    bpy.ops.shapespace.read_model()
    facts["model_info"] = s.model_info
    select_only(scan)
    bpy.ops.ed.undo_push(message="scan imported")
    t = time.perf_counter()
    bpy.ops.shapespace.fit_model("EXEC_DEFAULT", True, alignment="AUTO")   # True: push an undo step
    facts["fit_seconds_in_blender"] = time.perf_counter() - t
    fit = C.active_object
    facts["fit_name"] = fit.name
    facts["fit_selected_active"] = fit.select_get() and not scan.select_get()
    facts["fit_collection_is_scan's"] = fit.users_collection[0] == scan.users_collection[0]
    facts["fit_vertices"] = len(fit.data.vertices)
    model = shapespace.load_model(cfg["pca"])
    facts["model_vertices"] = model.n_vertices
    t = time.perf_counter()
    ref = shapespace.fit(model, pts, align="auto")
    facts["fit_seconds_core_in_process"] = time.perf_counter() - t
    d = attribute(fit, "fit_distance")
    facts["distance_max_abs_diff"] = float(np.max(np.abs(d - ref.distances)))
    facts["distance_scale"] = float(np.max(ref.distances))
    facts["placement_max_diff"] = float(np.max(np.abs(world_vertices(fit) - np.asarray(ref.vertices))))
    facts["scan_diagonal"] = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    facts["fit_props"] = {k: fit[k] for k in ("fit_median_mm", "fit_max_mm", "fit_time_s", "fit_alignment",
                                              "fit_units", "fit_units_inferred", "fit_kind") if k in fit}
    facts["core_median"] = ref.distance_stats()["median"]
    facts["fit_params_len"] = len(fit["fit_params"]) if "fit_params" in fit else -1
    facts["fit_report_keys"] = sorted(json.loads(fit["fit_report"])) if "fit_report" in fit else []
    col = fit.data.color_attributes.active_color
    facts["color_attribute"] = col.name if col else None
    facts["material_uses_colors"] = any(n.type == "VERTEX_COLOR" and n.layer_name == "fit_error"
                                        for m in fit.data.materials if m and m.node_tree
                                        for n in m.node_tree.nodes)
    facts["shape_keys"] = [k.name for k in fit.data.shape_keys.key_blocks] if fit.data.shape_keys else []
    if fit.data.shape_keys:     # +1 sd of PC1, in world coordinates
        kb = fit.data.shape_keys.key_blocks["PC01"]
        co = np.empty(len(kb.data) * 3, dtype=np.float32)
        kb.data.foreach_get("co", co)
        m = np.array(fit.matrix_world)
        key_world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
        # the fitted mesh (with its detail stage) moved by +1 sd of PC1
        step = (ref.transform.apply(model.reconstruct(ref.params + np.eye(model.n_params)[0] * model.std_[0]))
                - ref.transform.apply(model.reconstruct(ref.params)))
        expect = np.asarray(ref.vertices) + step
        facts["shape_key_max_diff"] = float(np.max(np.abs(key_world - expect)))
    facts["panel_after"] = draw_panels()
    facts["panel_last_fit"] = {"object": s.last_object, "median": s.last_median, "units": s.last_units,
                               "alignment": s.last_alignment}

    # ---- undo removes the fit, redo brings it back --------------------------------
    name, scan_name = fit.name, scan.name
    bpy.ops.ed.undo()       # undo invalidates the Python references to Blender data
    facts["after_undo"] = {"fit": name in bpy.data.objects, "scan": scan_name in bpy.data.objects}
    bpy.ops.ed.redo()
    facts["after_redo_fit"] = name in bpy.data.objects
    scan = bpy.data.objects[scan_name]
    s = C.scene.shapespace

    # ---- refusals: no point cloud, too few points, no model ------------------------
    bpy.ops.object.empty_add(location=(0, 0, 0))
    facts["refused_empty"] = refused()
    bpy.ops.mesh.primitive_plane_add()      # 4 vertices: poll passes, the core refuses
    facts["refused_plane"] = refused(units="MM", alignment="AUTO")
    select_only(scan)
    facts["refused_bad_model"] = refused(model_path=str(out / "missing.npz"))
    bpy.ops.object.mode_set(mode="EDIT")
    facts["refused_edit_mode"] = refused()
    bpy.ops.object.mode_set(mode="OBJECT")
    for o in [o for o in bpy.data.objects if o.type == "EMPTY" or o.name.startswith("Plane")]:
        bpy.data.objects.remove(o)

    # ---- landmarks: lmk.<name> empties, then vertex groups --------------------------
    from shapespace.io.landmarks import read_landmarks
    names, lm_file = read_landmarks(cfg["landmarks"])
    m = np.array(scan.matrix_world)
    lm_world = lm_file @ m[:3, :3].T + m[:3, 3]
    for n, p in zip(names, lm_world):
        e = bpy.data.objects.new(f"lmk.{n}", None)
        e.location = p
        C.scene.collection.objects.link(e)
    select_only(scan)
    bpy.ops.shapespace.fit_model(alignment="LANDMARKS")
    f = C.active_object
    facts["landmark_empties_fit"] = {"alignment": f["fit_alignment"], "median": f["fit_median_mm"]}
    lm_fit_distances = attribute(f, "fit_distance")

    # ---- a Point Cloud object (the same points, landmarks from the same empties) ------
    select_only(scan)
    bpy.ops.object.duplicate()
    targets = bpy.ops.object.convert.get_rna_type().properties["target"].enum_items.keys()
    if "POINTCLOUD" in targets:             # Blender 4.3 and later
        bpy.ops.object.convert(target="POINTCLOUD")
    pc = C.active_object
    pc.name = "scan_points"
    facts["pointcloud_type"] = pc.type
    bpy.ops.shapespace.fit_model()          # the scene's alignment: landmarks if any, else automatic
    f = C.active_object
    facts["pointcloud_fit"] = {"name": f.name, "vertices": len(f.data.vertices), "alignment": f["fit_alignment"],
                               "distance_max_abs_diff": float(np.max(np.abs(attribute(f, "fit_distance")
                                                                            - lm_fit_distances)))}
    for o in [o for o in bpy.data.objects if o.name.startswith("lmk.")]:
        bpy.data.objects.remove(o)
    for n, p in zip(names, lm_world):
        i = int(np.argmin(((pts - p) ** 2).sum(1)))
        scan.vertex_groups.new(name=n).add([i], 1.0, "REPLACE")
    select_only(scan)
    bpy.ops.shapespace.fit_model("INVOKE_DEFAULT", alignment="LANDMARKS")   # headless invoke: synchronous
    f = C.active_object
    facts["landmark_groups_fit"] = {"alignment": f["fit_alignment"], "median": f["fit_median_mm"]}

    # ---- the interface's path: worker thread, timer polling, Esc -----------------------
    select_only(pc)
    facts["modal_fit"] = modal_fit(alignment="AUTO")
    select_only(pc)
    facts["modal_esc"] = modal_fit(esc=True, model_path=cfg["wavelet"], alignment="AUTO")

    # ---- operator settings override the scene's ---------------------------------------
    select_only(pc)
    bpy.ops.shapespace.fit_model(model_path=cfg["wavelet"], alignment="AUTO", max_level=1, samples=5)
    f = C.active_object
    wav = shapespace.load_model(cfg["wavelet"])
    facts["wavelet_fit"] = {"vertices": len(f.data.vertices), "model_vertices": wav.n_vertices,
                            "kind": f["fit_kind"], "shape_keys": bool(f.data.shape_keys),
                            "median": f["fit_median_mm"]}
    facts["scene_model_after_override"] = s.model_path

    # ---- add samples, train from them ------------------------------------------------
    bpy.ops.shapespace.add_sample(kind="MEAN")
    mean = C.active_object
    facts["mean_sample"] = {"name": mean.name, "vertices": len(mean.data.vertices),
                            "max_diff_mm": float(np.max(np.abs(
                                world_vertices(mean) - (model.mean_ @ np.array(mean.matrix_world)[:3, :3].T
                                                        + np.array(mean.matrix_world)[:3, 3])))),
                            "groups": len(mean.vertex_groups)}
    samples = [mean]
    for seed in (1, 2, 3, 4):
        bpy.ops.shapespace.add_sample(kind="RANDOM", seed=seed)
        samples.append(C.active_object)
    facts["random_names"] = [o.name for o in samples[1:]]
    facts["random_differ"] = bool(np.abs(world_vertices(samples[1]) - world_vertices(samples[2])).max() > 0.1)
    select_only(*samples)
    s.train_components = 3
    trained = out / "trained_pca.npz"
    bpy.ops.shapespace.train_from_selected(filepath=str(trained))
    tm = shapespace.load_model(str(trained))
    facts["trained"] = {"exists": trained.is_file(), "kind": tm.kind, "vertices": tm.n_vertices,
                        "params": tm.n_params, "landmarks": sorted(tm.landmarks_),
                        "scene_model": s.model_path, "info": s.model_info}
    select_only(samples[0], f)          # different topologies
    try:
        bpy.ops.shapespace.train_from_selected(filepath=str(out / "bad.npz"))
        facts["train_mismatch"] = None
    except RuntimeError as exc:
        facts["train_mismatch"] = {"message": str(exc).strip(), "written": (out / "bad.npz").exists()}

    # ---- a poor fit: a plane, no alignment: the verdict on the object, in the panel, as a WARNING ----
    g = np.mgrid[-100:100:4.0, -100:100:4.0].reshape(2, -1).T
    plane_mesh = bpy.data.meshes.new("plane")
    plane_mesh.from_pydata([tuple(p) for p in np.c_[g, np.full(len(g), 300.0)]], [], [])
    plane = bpy.data.objects.new("plane", plane_mesh)
    C.scene.collection.objects.link(plane)
    select_only(plane)
    print("POOR FIT START", flush=True)
    bpy.ops.shapespace.fit_model(model_path=cfg["pca"], alignment="NONE", units="MM")
    print("POOR FIT END", flush=True)
    pf = C.active_object
    facts["poor_fit"] = {"object": pf.name, "quality": pf.get("fit_quality"), "ok": pf.get("fit_quality_ok"),
                         "panel": s.last_quality,
                         "report_quality": json.loads(pf["fit_report"])["quality"]["verdict"]}
    select_only(plane)
    facts["auto_on_plane"] = refused(model_path=cfg["pca"], alignment="AUTO", units="MM")

    # ---- saved with the .blend ----------------------------------------------------------
    s.tau, s.alignment = 7.5, "AUTO"
    blend = out / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    s = bpy.context.scene.shapespace
    fit = bpy.data.objects["synthetic_scan_fit"]
    facts["reloaded"] = {"tau": round(s.tau, 6), "alignment": s.alignment, "model_path": s.model_path,
                         "fit_median_mm": fit["fit_median_mm"], "fit_distance": len(fit.data.attributes["fit_distance"].data)}


try:
    main()
except Exception:
    facts["crash"] = traceback.format_exc()
finally:
    from bpy_facts import finish
    finish(facts, out)
