
import numpy as np
import pytest

import shapespace
from shapespace.data import load_training_set
from shapespace.errors import ShapespaceError
from shapespace.io.modelfile import save_model
from shapespace.store import load_model
from shapespace.models.pca import PCAModel


@pytest.fixture(scope="module")
def model():
    return PCAModel(8).fit(load_training_set("synthetic:15", seed=1))


def test_round_trip(model, tmp_path):
    path = tmp_path / "m.npz"
    save_model(model, path)
    loaded = shapespace.load_model(path)
    assert isinstance(loaded, PCAModel)
    np.testing.assert_array_equal(loaded.mean_, model.mean_)
    np.testing.assert_array_equal(loaded.components_, model.components_)
    np.testing.assert_array_equal(loaded.std_, model.std_)
    np.testing.assert_array_equal(loaded.faces_, model.faces_)
    assert loaded.landmarks_ == model.landmarks_
    assert loaded.units_ == "mm"
    assert loaded.training_["n_shapes"] == 15
    params = np.linspace(-1, 1, 8) * model.std_
    np.testing.assert_array_equal(loaded.reconstruct(params), model.reconstruct(params))
    # readable without pickles
    with np.load(path, allow_pickle=False) as data:
        assert int(data["format_version"]) == 1 and str(data["kind"]) == "pca"


def _rewrite(model, path, **changes):
    arrays = model.to_arrays()
    for key, value in changes.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("changes, message", [
    ({"format_version": np.array(99)}, "unsupported model format version 99"),
    ({"kind": np.array("spline")}, "unknown model kind 'spline'"),
    ({"mean": None}, "missing key 'mean'"),
    ({"components": None}, "missing key 'components'"),
    ({"components": np.zeros((8, 10, 3))}, "components has shape"),
    ({"mean": np.zeros((5, 2))}, "mean has shape"),
    ({"faces": np.array([[0, 1, 10 ** 6]])}, "faces index"),
    ({"landmark_indices": np.array([0])}, "landmark_names"),
])
def test_bad_model_files(model, tmp_path, changes, message):
    path = _rewrite(model, tmp_path / "bad.npz", **changes)
    with pytest.raises(ShapespaceError) as info:
        load_model(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_not_a_model(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(ShapespaceError, match="not a shapespace model file"):
        load_model(text)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ShapespaceError, match="not a shapespace model file"):
        load_model(other)
    with pytest.raises(ShapespaceError, match="no such model file"):
        load_model(tmp_path / "missing.npz")


def test_pickled_object_refused(model, tmp_path):
    path = tmp_path / "pickled.npz"
    arrays = model.to_arrays()
    arrays["training"] = np.array([{"evil": 1}], dtype=object)
    np.savez(path, **arrays)
    with pytest.raises(ShapespaceError, match="not a shapespace model file"):
        load_model(path)


def test_save_is_atomic(model, tmp_path, monkeypatch):
    path = tmp_path / "m.npz"

    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError):
        save_model(model, path)
    assert list(tmp_path.iterdir()) == []
