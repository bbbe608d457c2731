import numpy as np
import pytest

from shapespace.data import from_meshes, load_training_set
from shapespace.data import ict
from shapespace.errors import ShapespaceError
from shapespace.io.meshes import write_ply


def test_ict_npz_sampling(ict_npz):
    ts = load_training_set(ict_npz, samples=10, seed=3)
    assert ts.shapes.shape == (10, 6706, 3) and ts.faces.shape == (13120, 3)
    again = load_training_set(ict_npz, samples=10, seed=3)
    np.testing.assert_array_equal(ts.shapes, again.shapes)
    assert not np.array_equal(ts.shapes, load_training_set(ict_npz, samples=10, seed=4).shapes)
    assert ts.landmarks["30"] == ts.landmarks["nose_tip"]
    assert len([k for k in ts.landmarks if k.isdigit()]) == 68
    # a face is about 14 cm wide: millimetres
    width = np.ptp(ts.shapes[0][:, 0])
    assert 100 < width < 250


def test_ict_folder_matches_npz(ict_npz):
    folder = ict_npz.parent / "FaceXModel"
    neutral, modes, faces, landmarks = ict.load_ict_folder(folder)
    n_neutral, n_modes, n_faces, _ = ict.load_ict_npz(ict_npz)
    assert neutral.shape == (6706, 3) and modes.shape == (3, 6706, 3)
    np.testing.assert_allclose(neutral, n_neutral, atol=1e-3)          # cm -> mm
    np.testing.assert_allclose(modes, n_modes[:3], atol=1e-3)
    assert faces.shape[0] * 1 == n_faces.shape[0]
    assert set(map(tuple, np.sort(faces, axis=1))) == set(map(tuple, np.sort(n_faces, axis=1)))
    assert landmarks["nose_tip"] == 30 or "nose_tip" in landmarks
    ts = load_training_set(folder, samples=5, seed=0)
    assert ts.shapes.shape == (5, 6706, 3)


def test_mesh_folder_keeps_order_and_refuses_mismatch(tmp_path):
    synth = load_training_set("synthetic:3", seed=2)
    for i, shape in enumerate(synth.shapes):
        write_ply(tmp_path / f"face{i}.ply", shape, synth.faces)
    ts = load_training_set(tmp_path)
    np.testing.assert_allclose(ts.shapes, synth.shapes)
    np.testing.assert_array_equal(ts.faces, synth.faces)
    # a mesh with another vertex count is refused with its name
    write_ply(tmp_path / "face9.ply", synth.shapes[0][:-1], synth.faces[:10])
    with pytest.raises(ShapespaceError, match="face9.ply"):
        load_training_set(tmp_path)
    (tmp_path / "face9.ply").unlink()
    faces = synth.faces.copy()
    faces[0] = faces[0][::-1]
    write_ply(tmp_path / "face8.ply", synth.shapes[1], faces)
    with pytest.raises(ShapespaceError, match="face8.ply: triangles differ"):
        from_meshes(sorted(tmp_path.glob("*.ply")))


def test_bad_sources(tmp_path):
    with pytest.raises(ShapespaceError, match="no such file"):
        load_training_set(tmp_path / "nothing")
    with pytest.raises(ShapespaceError, match="no meshes"):
        load_training_set(tmp_path)
    with pytest.raises(ShapespaceError, match="synthetic"):
        load_training_set("synthetic:many")
