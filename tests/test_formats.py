"""The format registry (shapespace.io.formats): every record's functions exist, no suffix is claimed
twice for one role, and the readers, writers and checks that go by suffix follow the registry."""
from pathlib import Path

import numpy as np
import pytest

from shapespace.errors import ShapespaceError
from shapespace.io import formats
from shapespace.io.meshes import MESH_OUTPUT_SUFFIXES, check_mesh_output, read_mesh, write_mesh
from shapespace.io.scans import SCAN_SUFFIXES, read_scan


def test_every_registered_function_resolves():
    for fmt in formats.FORMATS:
        assert fmt.suffixes and all(s == s.lower() and s.startswith(".") for s in fmt.suffixes)
        assert fmt.description and "\n" not in fmt.description
        assert fmt.holds <= {formats.MESH, formats.CLOUD, formats.HEAD, formats.COLOURS}
        for which in ("reader", "writer", "head_writer"):
            if getattr(fmt, which) is not None:
                assert callable(fmt.function(which)), (fmt.name, which)


@pytest.mark.parametrize("role", sorted(formats.ROLES))
def test_a_suffix_names_one_format_per_role(role):
    found = formats.suffixes(role)
    assert found and len(found) == len(set(found))
    names = [f.name for f in formats.formats(role)]
    assert len(names) == len(set(names))
    for fmt in formats.formats(role):
        for suffix in fmt.suffixes:
            assert formats.find(Path("x" + suffix.upper()), role) is fmt


def test_the_io_lists_come_from_the_registry():
    assert MESH_OUTPUT_SUFFIXES == (".ply", ".obj", ".off", ".stl")
    assert set(SCAN_SUFFIXES) == {".ply", ".obj", ".off", ".stl", ".vtk", ".xyz", ".txt", ".pts", ".csv", ".asc"}
    assert formats.cloud_writers() == ".ply, .obj or .off"
    from shapespace.batch import plan
    assert plan.SCAN_SUFFIXES == SCAN_SUFFIXES
    assert plan.output_names("s", head="obj")["head_mtl"] == "s_head.mtl"


def test_unknown_suffixes_and_names_list_the_registered_ones(tmp_path):
    with pytest.raises(ShapespaceError, match=r"use one of \.ply, \.obj, \.off, \.stl"):
        check_mesh_output(tmp_path / "m.xyz")
    (tmp_path / "s.abc").write_text("1 2 3\n")
    with pytest.raises(ShapespaceError, match="unknown scan format '.abc'.*" + r"\.vtk, \.xyz"):
        read_scan(tmp_path / "s.abc")
    with pytest.raises(ShapespaceError, match="unknown mesh format '.abc'"):
        read_mesh(tmp_path / "s.abc")
    with pytest.raises(ShapespaceError, match="unknown format 'xyz' for write-mesh"):
        write_mesh(tmp_path / "m.bin", np.zeros((3, 3)), [[0, 1, 2]], fmt="xyz")


def test_a_new_format_is_one_record(tmp_path, monkeypatch):
    """A format added to the registry is read, written and checked by the generic functions."""
    import dataclasses
    ply = formats.named("ply", "write-mesh")
    extra = dataclasses.replace(ply, name="ply2", suffixes=(".ply2",), head_writer=None)
    monkeypatch.setattr(formats, "FORMATS", formats.FORMATS + (extra,))
    v, f = np.eye(3) * 100.0, np.array([[0, 1, 2]])
    path = check_mesh_output(tmp_path / "m.ply2")
    write_mesh(path, v, f)
    np.testing.assert_array_equal(read_mesh(path)[1], f)
    assert read_scan(path, units="mm").points.shape == (3, 3)
