"""Landmarks as real markups are (issue 33, items 10 and 11).

* Every label vocabulary menpo has written for the 68-point markup reads as the Multi-PIE numbers.
* A landmark file that ``batch`` finds but cannot use: automatic alignment and a warning, not a failure.
* The fit-quality verdict on a realistic 68-point markup. There is no real 68-point markup of a 3D
  scan in ``../shared``, so the test builds one from real data: a held-out ICT-FaceKit identity
  (a registered light-stage face), given a beard (the lower face thickened 8 mm along its normal) and
  hair over the forehead (12 mm), posed, and marked up as a human annotator marks a 2D image of it:
  the 51 inner points where the image shows them (1 mm of click noise in the image, lifted onto the
  surface along the view), the jaw contour 0-16 on the face's outline in the image (the nearest
  occluding contour, on the beard), 10 to 30 mm from the mesh's jaw vertex as on real markups.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from shapespace.errors import ShapespaceError
from shapespace.io.landmarks import IBUG68_LABELS, read_landmarks

from conftest import shared_data

#: menpo's older ``ibug_68_points`` labels (pybug, menpo <= 0.4) -> (first Multi-PIE number, count)
OLD_LABELS = {"chin": (0, 17), "leye": (36, 6), "reye": (42, 6), "leyebrow": (17, 5), "reyebrow": (22, 5),
              "mouth": (48, 20), "nose": (27, 9)}


def _write(path, doc) -> Path:
    Path(path).write_text(json.dumps(doc), encoding="utf-8")
    return Path(path)


def _points(n=68, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)) * 40


def _v2(points, labels, order=None):
    """An LJSON v2 document: ``labels`` {label: Multi-PIE numbers}, the points stored in ``order``."""
    order = list(range(len(points))) if order is None else order
    pos = {mp: k for k, mp in enumerate(order)}
    return {"version": 2, "labels": [{"label": lb, "mask": [pos[i] for i in idx]} for lb, idx in labels.items()],
            "landmarks": {"points": [list(points[i]) for i in order], "connectivity": []}}


def _by_name(path):
    names, pts = read_landmarks(path)
    return dict(zip(names, pts.tolist()))


# ------------------------------------------------------------------ item 11: menpo's vocabularies
def test_ljson_older_labels_by_label_and_mask(tmp_path):
    """``chin, leye, reye, leyebrow, reyebrow, nose, mouth`` (menpo's image sides: leye is 36-41), points in any order."""
    pts = _points()
    labels = {lb: list(range(a, a + n)) for lb, (a, n) in OLD_LABELS.items()}
    # the labels' blocks in another order (as menpo counts them, a label's k-th point is its k-th in the file)
    order = [i for lb in ("mouth", "reye", "chin", "nose", "leyebrow", "leye", "reyebrow") for i in labels[lb]]
    got = _by_name(_write(tmp_path / "old.ljson", _v2(pts, labels, order)))
    assert sorted(got, key=int) == [str(i) for i in range(68)]
    np.testing.assert_allclose([got[str(i)] for i in range(68)], pts)
    # menpo <= 0.3 kept an 'all' label beside the parts; LJSON v1 groups (pybug) and v3 groups
    doc = _v2(pts, dict(labels, all=list(range(68))))
    assert _by_name(_write(tmp_path / "all.ljson", doc)) == _by_name(tmp_path / "old.ljson")
    v1 = {"version": 1, "groups": [{"label": lb, "connectivity": [],
                                    "landmarks": [{"point": list(pts[i])} for i in idx]} for lb, idx in labels.items()]}
    v3 = {"version": 3, "groups": {"ibug_68_points": _v2(pts, labels)}}
    for name, d in (("v1", v1), ("v3", v3)):
        assert _by_name(_write(tmp_path / f"{name}.ljson", d)) == _by_name(tmp_path / "old.ljson"), name


def test_ljson_whole_markup_labels_and_boolean_masks(tmp_path):
    """``tri`` (face_ibug_68_trimesh) or ``all`` alone over 68 points: in order; masks as booleans; agreeing groups."""
    pts = _points()
    expected = {str(i): list(p) for i, p in enumerate(pts)}
    for label in ("tri", "all"):
        got = _by_name(_write(tmp_path / f"{label}.ljson", _v2(pts, {label: list(range(68))})))
        np.testing.assert_allclose([got[str(i)] for i in range(68)], pts)
    boolean = _v2(pts, {lb: list(range(a, a + n)) for lb, (a, n) in IBUG68_LABELS.items()})
    for entry, (a, n) in zip(boolean["labels"], IBUG68_LABELS.values()):
        entry["mask"] = [a <= i < a + n for i in range(68)]
    got = _by_name(_write(tmp_path / "bool.ljson", boolean))
    np.testing.assert_allclose([got[str(i)] for i in range(68)], pts)
    parts = _v2(pts, {lb: list(range(a, a + n)) for lb, (a, n) in IBUG68_LABELS.items()})
    both = {"version": 3, "groups": {"face_ibug_68": parts, "face_ibug_68_trimesh": _v2(pts, {"tri": list(range(68))})}}
    got = _by_name(_write(tmp_path / "both.ljson", both))
    assert got.keys() == expected.keys()
    np.testing.assert_allclose([got[str(i)] for i in range(68)], pts)
    moved = _v2(pts[::-1], {"tri": list(range(68))})
    clash = {"version": 3, "groups": {"face_ibug_68": parts, "face_ibug_68_trimesh": moved}}
    with pytest.raises(ShapespaceError, match="several landmark groups .* that disagree"):
        read_landmarks(_write(tmp_path / "clash.ljson", clash))


def test_ljson_smaller_forms_of_the_markup(tmp_path):
    """menpo's 66- (inner mouth corners out, corners listed twice), 65- (closed mouth), 51- and 49-point forms."""
    full = _points()
    ibug = {lb: (a, n) for lb, (a, n) in IBUG68_LABELS.items()}
    keep66 = [i for i in range(68) if i not in (60, 64)]
    pts66 = full[keep66]
    at = {mp: k for k, mp in enumerate(keep66)}
    labels66 = {lb: [at[i] for i in range(a, a + n) if i in at] for lb, (a, n) in ibug.items()}
    labels66["mouth"] = labels66["mouth"] + [at[48], at[54]]          # face_ibug_66 repeats the corners
    doc = {"version": 2, "labels": [{"label": lb, "mask": m} for lb, m in labels66.items()],
           "landmarks": {"points": pts66.tolist()}}
    got = _by_name(_write(tmp_path / "66.ljson", doc))
    assert sorted(got, key=int) == [str(i) for i in keep66]
    np.testing.assert_allclose([got[str(i)] for i in keep66], pts66)
    # ibug_68_closed_mouth (old labels): 65 points, mouth 48-64
    labels65 = {lb: list(range(a, min(a + n, 65))) for lb, (a, n) in OLD_LABELS.items()}
    got = _by_name(_write(tmp_path / "65.ljson", {"version": 2, "labels": [{"label": lb, "mask": m} for lb, m in
                                                                              labels65.items()],
                                                  "landmarks": {"points": full[:65].tolist()}}))
    assert sorted(got, key=int) == [str(i) for i in range(65)]
    # face_ibug_49: no jaw and no inner corners
    keep49 = [i for i in keep66 if i >= 17]
    at = {mp: k for k, mp in enumerate(keep49)}
    labels49 = [{"label": lb, "mask": [at[i] for i in range(a, a + n) if i in at]}
                for lb, (a, n) in ibug.items() if lb != "jaw"]
    got = _by_name(_write(tmp_path / "49.ljson", {"version": 2, "labels": labels49,
                                                  "landmarks": {"points": full[keep49].tolist()}}))
    np.testing.assert_allclose([got[str(i)] for i in keep49], full[keep49])


@pytest.mark.parametrize("labels, fragment", [
    ({"jaw": range(0, 17), "chin": range(17, 34)}, "labels 'jaw' and 'chin' are both menpo's 'jaw'"),
    ({"leye": range(0, 5)}, "label 'leye' has 5 points; menpo's iBUG 68 labelling has 6"),
    ({"mouth": range(0, 19)}, "label 'mouth' has 19 points"),
    ({"brows": range(0, 10)}, "cannot tell which landmarks the points are from the labels (brows)"),
])
def test_ljson_labels_that_cannot_be_mapped(tmp_path, labels, fragment):
    doc = {"version": 2, "labels": [{"label": lb, "mask": list(m)} for lb, m in labels.items()],
           "landmarks": {"points": _points(34).tolist()}}
    path = _write(tmp_path / "bad.ljson", doc)
    with pytest.raises(ShapespaceError) as err:
        read_landmarks(path)
    assert str(err.value).startswith(str(path)) and fragment in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("mask, fragment", [
    ([0, 1.5], "mask entry 1.5 is not a point index"), ([0, "1"], "mask entry '1' is not a point index"),
    ([0, 99], "points outside the 3 points"), ([-1], "points outside the 3 points"),
    ([True, False], "2 mask values for 3 points"), ({"0": 1}, "mask is dict, not a list"),
])
def test_ljson_bad_masks(tmp_path, mask, fragment):
    doc = {"version": 2, "labels": [{"label": "nose_tip", "mask": mask}],
           "landmarks": {"points": _points(3).tolist()}}
    path = _write(tmp_path / "mask.ljson", doc)
    with pytest.raises(ShapespaceError, match=None) as err:
        read_landmarks(path)
    assert fragment in str(err.value), str(err.value)


# ------------------------------------------------------------------ item 11: batch falls back
def _synthetic_scan(folder, stem, seed):
    """A posed synthetic point cloud ``<stem>.ply`` and its 8 landmarks (mm) by name."""
    from shapespace import synth
    from shapespace.fitting import DEFAULT_LANDMARKS
    from shapespace.io.meshes import write_ply
    scan = synth.scan(synth.random_identity(np.random.default_rng(seed), scale=0.8), seed=seed, n_points=3000,
                      noise_mm=0.3)
    write_ply(Path(folder) / f"{stem}.ply", scan["points"])
    return Path(folder) / f"{stem}.ply", {n: scan["landmarks"][n] for n in DEFAULT_LANDMARKS}


def test_batch_falls_back_to_automatic_alignment(cli_models, tmp_path, capsys):
    """A found landmark file that cannot be used: the scan is aligned automatically, with a warning line."""
    from shapespace.batch import fit_many
    from shapespace.cli import main
    model = cli_models[0]
    scans = tmp_path / "scans"
    scans.mkdir()
    _synthetic_scan(scans, "labels", 1)
    _write(scans / "labels.ljson", {"version": 2, "labels": [{"label": "brows", "mask": [0, 1, 2]}],
                                    "landmarks": {"points": _points(3).tolist()}})
    _synthetic_scan(scans, "broken", 2)
    (scans / "broken.csv").write_text("x,y,z\n1,2\n")
    _, good = _synthetic_scan(scans, "good", 3)
    (scans / "good.csv").write_text("".join(f"{n},{p[0]},{p[1]},{p[2]}\n" for n, p in good.items()))
    items = {Path(i.scan).stem: i for i in fit_many(model, sorted(scans.glob("*.ply")), workers=0)}
    assert {k: i.status for k, i in items.items()} == {"labels": "ok", "broken": "ok", "good": "ok"}
    for stem in ("labels", "broken"):
        item = items[stem]
        assert item.result.settings["alignment"]["method"] == "auto", stem
        assert item.warning.startswith("landmarks not used, aligned automatically: " + str(scans / stem))
        assert item.result.settings["alignment"]["landmarks_unusable"] == item.warning
    assert "cannot tell which landmarks" in items["labels"].warning
    assert items["good"].warning == "" and items["good"].result.settings["alignment"]["method"] == "landmarks"
    # asked for landmarks: the scan fails, as before
    forced = list(fit_many(model, [scans / "labels.ply"], workers=0, align="landmarks"))
    assert forced[0].status == "failed" and "cannot tell which landmarks" in forced[0].error

    capsys.readouterr()
    assert main(["batch", str(model), str(scans), "--out", str(tmp_path / "out"), "--workers", "0",
                 "--strict"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "labels.ply" in ln)
    assert "] ok " in line and "; warning: landmarks not used, aligned automatically: " in line
    import csv
    with open(tmp_path / "out" / "summary.csv", encoding="utf-8") as fh:
        rows = {Path(r["scan"]).name: r for r in csv.DictReader(fh)}
    assert rows["labels.ply"]["alignment"] == "auto" and rows["labels.ply"]["warning"].startswith("landmarks not used")
    assert rows["good.ply"]["warning"] == "" and rows["good.ply"]["alignment"] == "landmarks"
    report = json.loads((tmp_path / "out" / "broken.json").read_text())
    assert report["settings"]["alignment"]["landmarks_unusable"].startswith("landmarks not used")


# ------------------------------------------------------------------ item 10: a realistic markup
def _lift(vertices, faces, xy, near_z, window=6.0):
    """The first surface point under each image point ``xy`` (k, 2) seen along -z, within
    ``window`` mm of ``near_z`` (k,) (the feature the annotator clicked); NaN rows where none."""
    tri = vertices[faces]
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    out = np.full((len(xy), 3), np.nan)
    for i, p in enumerate(xy):
        u = ((p[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[1] - a[:, 1])) / det
        v = ((b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (p[0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
        inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
        z = ((1 - u - v) * tri[:, 0, 2] + u * tri[:, 1, 2] + v * tri[:, 2, 2])[inside]
        z = z[np.abs(z - near_z[i]) < window]
        if z.size:
            out[i] = [p[0], p[1], z.max()]
    return out


def _outline_point(vertices, normals, vertex, strip=2.5):
    """Where an annotator puts a jaw point: on the face's outline in the image, i.e. the nearest point
    of the occluding contour (|n_z| < 0.15) outward from the mesh's jaw vertex in the image."""
    p2 = vertices[vertex, :2]
    out2 = normals[vertex, :2] / np.linalg.norm(normals[vertex, :2])
    rel = vertices[:, :2] - p2
    along, across = rel @ out2, np.abs(rel @ np.array([-out2[1], out2[0]]))
    cand = np.flatnonzero((across < strip) & (along > -5.0) & (np.abs(normals[:, 2]) < 0.15))
    if not cand.size:
        return vertices[vertex]
    return vertices[cand[np.argmin(np.linalg.norm(vertices[cand] - vertices[vertex], axis=1))]]


def annotate_68(vertices, faces, lm_vertices, seed, noise_mm=1.0):
    """A 68-point markup of a mesh seen along -z, placed as on a 2D image (see the module docstring)."""
    from shapespace.geometry.surface import vertex_normals
    normals = vertex_normals(vertices, faces)
    own = vertices[lm_vertices[17:]]
    clicked = own[:, :2] + np.random.default_rng(seed).normal(0.0, noise_mm, (51, 2))
    inner = _lift(vertices, faces, clicked, own[:, 2])
    miss = np.isnan(inner[:, 0])                 # in an eye or the mouth opening: on the lid / lip margin
    inner[miss] = own[miss]
    jaw = np.array([_outline_point(vertices, normals, v) for v in lm_vertices[:17]])
    return np.vstack([jaw, inner])


def hair_and_beard(face, faces, lm_vertices, beard_mm=8.0, hair_mm=12.0):
    """The face with a beard (below the mouth corners, thickened along the normal) and hair above the brows."""
    from shapespace.geometry.surface import vertex_normals
    n = vertex_normals(face, faces)
    y_mouth = face[lm_vertices[[48, 54]], 1].mean()
    y_brow = face[lm_vertices[17:27], 1].max()
    w_beard = np.clip((y_mouth - face[:, 1]) / 15.0, 0, 1)
    w_hair = np.clip((face[:, 1] - (y_brow + 30.0)) / 10.0, 0, 1)
    return face + (beard_mm * w_beard + hair_mm * w_hair)[:, None] * n


def _ljson_old_labels(points68):
    """The 68 points as menpo's older ``ibug_68_points`` LJSON v2 (chin, leye, ... labels)."""
    return _v2(points68, {lb: list(range(a, a + n)) for lb, (a, n) in OLD_LABELS.items()})


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    """A PCA model of 100 ICT identities; two held-out identities with hair and a beard, posed, as PLY
    scans with their realistic 68-point markups; the jaw's shifts from the mesh vertices (mm)."""
    import shapespace
    from scipy.spatial.transform import Rotation
    from shapespace.data import load_training_set
    from shapespace.io.meshes import write_ply
    tmp = tmp_path_factory.mktemp("markup")
    ts = load_training_set(shared_data("ict-facekit", "ict_narrow_face_mm.npz"), samples=102, seed=0)
    model = shapespace.PCAModel(n_components=30).fit(ts.subset(np.arange(100)))
    shapespace.save_model(model, tmp / "ict_pca.npz")
    lmi = np.array([ts.landmarks[str(i)] for i in range(68)])
    cases = {}
    for name, ident, pose in (("frontal", 100, [0, 0, 0]), ("turned", 101, [3, 8, -2])):
        rot = Rotation.from_euler("xyz", pose, degrees=True).as_matrix()
        move = np.array([20.0, -30.0, 400.0])
        posed = hair_and_beard(ts.shapes[ident], ts.faces, lmi) @ rot.T + move
        scan = tmp / f"{name}.ply"
        write_ply(scan, posed, ts.faces)
        lm = annotate_68(posed, ts.faces, lmi, seed=ident)
        shift = np.linalg.norm(lm - ((ts.shapes[ident] @ rot.T + move)[lmi]), axis=1)
        cases[name] = (scan, lm, shift)
    return tmp, model, cases


def _fit68(model, scan, points, path):
    import shapespace
    from shapespace.io.landmarks import write_landmarks
    write_landmarks(path, [str(i) for i in range(68)], points)
    return shapespace.fit(model, scan, landmarks=path).quality


@pytest.mark.data
def test_realistic_markups_are_ok(realistic):
    """Good fits of realistic 68-point markups are ok, though the jaw contour is 10-30 mm off; and the default 8."""
    import shapespace
    tmp, model, cases = realistic
    for name, (scan, lm, shift) in cases.items():
        print(name, "jaw shifts from the mesh vertices (mm):", np.round(shift[:17]).astype(int).tolist(),
              "inner max %.1f" % shift[17:].max())
        q = _fit68(model, scan, lm, tmp / f"{name}.csv")
        res = q["measures"]["landmark_residuals_mm"]
        jaw = np.array([res[str(i)] for i in range(17)])
        inner = np.array([res[str(i)] for i in range(17, 68)])
        print(name, q["verdict"], q["reasons"], "coverage %.3f covered rms %.2f mm" % (
            q["measures"]["coverage"], q["measures"]["covered_rms_mm"]), "jaw residuals", np.round(jaw).astype(int).tolist())
        assert q["measures"]["coverage"] > 0.99 and q["measures"]["covered_rms_mm"] < 2.0      # a good fit
        assert (jaw > 12).sum() >= 5 and jaw.max() > 20                 # what the verdict called poor
        assert inner.max() < 12
        assert q["verdict"] == "ok", q["reasons"]
        assert q["measures"]["contour_landmarks"] == [str(i) for i in range(17)]
        # the authors' 8 from the same markup: the chin is Multi-PIE 8, a contour point
        eight = shapespace.fit(model, scan, landmarks=lm[[36, 39, 42, 45, 30, 48, 54, 8]]).quality
        print(name, "8 landmarks:", eight["verdict"], eight["measures"]["landmark_residuals_mm"]["chin"])
        assert eight["verdict"] == "ok", eight["reasons"]
        assert eight["measures"]["contour_landmarks"] == ["chin"]
    assert cases["frontal"][2][:17].max() > 10


@pytest.mark.data
def test_realistic_markups_in_another_order_are_still_poor(realistic):
    """The contour's own tolerance hides no wrong markup: mirrored, numbered from 1, a reversed jaw."""
    from shapespace.fitting.quality import mirror_name
    tmp, model, cases = realistic
    scan, lm, _ = cases["frontal"]
    mirror = [int(mirror_name(str(i))) for i in range(68)]
    jaw_reversed = list(range(16, -1, -1)) + list(range(17, 68))
    q = {k: _fit68(model, scan, v, tmp / f"{k}.csv") for k, v in
         {"mirrored": lm[mirror], "shifted": np.roll(lm, -1, axis=0), "jaw_reversed": lm[jaw_reversed]}.items()}
    for k, v in q.items():
        print(k, v["reasons"])
        assert v["verdict"] == "poor", k
    assert any(r.startswith("the landmarks look mirrored") for r in q["mirrored"]["reasons"])
    assert any("off by +1" in r for r in q["shifted"]["reasons"])
    assert "(the jaw contour: 40 mm)" in " ".join(q["jaw_reversed"]["reasons"])


@pytest.mark.data
def test_realistic_markup_strict_fit_and_batch(realistic, capsys):
    """``fit --strict`` and ``batch --strict`` accept the good fit of a realistic markup in menpo's older labels."""
    from shapespace.cli import main
    tmp, model, cases = realistic
    scan, lm, _ = cases["frontal"]
    folder = tmp / "batch_scans"
    folder.mkdir()
    (folder / "face.ply").symlink_to(scan)
    ljson = _write(folder / "face.ljson", _ljson_old_labels(lm))
    assert main(["fit", str(tmp / "ict_pca.npz"), str(scan), "--landmarks", str(ljson), "-o",
                 str(tmp / "strict_fit.ply"), "--report", str(tmp / "strict_fit.json"), "--strict"]) == 0
    report = json.loads((tmp / "strict_fit.json").read_text())
    assert report["quality"]["verdict"] == "ok" and report["settings"]["alignment"]["method"] == "landmarks"
    capsys.readouterr()
    assert main(["batch", str(tmp / "ict_pca.npz"), str(folder), "--out", str(tmp / "batch_out"),
                 "--workers", "0", "--strict"]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 scans succeeded" in out and "warning" not in out
    report = json.loads((tmp / "batch_out" / "face.json").read_text())
    assert report["settings"]["alignment"]["landmarks"][:3] == ["0", "1", "2"]
