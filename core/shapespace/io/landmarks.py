"""Landmark files: named (or anonymous) 3D points.

Formats, chosen by suffix:

* ``.pp`` -- MeshLab picked points (XML ``<point x= y= z= active= name=/>``;
  inactive points are skipped);
* ``.json`` -- ``{"name": [x, y, z], ...}``, ``[{"name": .., "x": .., "y": ..,
  "z": ..}, ...]``, ``[[x, y, z], ...]``, Scalismo's ``[{"id": .., "coordinates":
  [x, y, z]}, ...]``, or any of them under a ``"landmarks"`` key;
* ``.ljson`` -- menpo's landmark JSON (versions 1 to 3, as menpo and
  menpo3d write it): labelled groups of points. Points are named by their
  labels: menpo's iBUG 68 labelling (``jaw``, ``left_eyebrow``,
  ``right_eyebrow``, ``nose``, ``left_eye``, ``right_eye``, ``mouth``, or
  the older ``chin``, ``leyebrow``, ``reyebrow``, ``nose``, ``leye``,
  ``reye``, ``mouth``; sides as the image shows them, so ``left_eye`` is the
  subject's right eye, 36-41) maps onto the Multi-PIE numbers ``"0"`` to
  ``"67"`` the models use (the k-th point of ``mouth``, in file order as
  menpo counts them, is ``48 + k``, wherever the label's points are in the
  file; menpo's 66-, 65-, 51- and 49-point forms too); ``all`` or ``tri``
  alone over 68 points numbers them in order; a label with one point names
  it (``nose_tip``). Labels are read by their masks (index lists or one
  boolean per point). Of several groups, those that can be named must
  agree. Points with ``null`` coordinates (not annotated) are skipped;
* ``.csv`` and ``.txt`` -- text, one landmark a line: ``x y z`` or
  ``name x y z``, separated by commas or whitespace (commas win when a line
  has one), ``#`` comments, an optional header line.

Any other suffix is refused with the list of supported ones.
"""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..errors import ShapespaceError
from ..errors import one_line as _one_line
from .atomic import write_bytes_atomic
from .files import existing_file, read_text

__all__ = ["read_landmarks", "write_landmarks"]

LANDMARK_SUFFIXES = (".pp", ".json", ".csv", ".txt")
#: what :func:`read_landmarks` reads (the writer writes :data:`LANDMARK_SUFFIXES`)
READ_SUFFIXES = (".pp", ".json", ".ljson", ".csv", ".txt")
#: menpo's iBUG 68 labels -> (first Multi-PIE number, number of points). menpo names sides as an
#: image shows them: its ``left_eye`` is the subject's right eye (Multi-PIE 36-41)
IBUG68_LABELS = {"jaw": (0, 17), "left_eyebrow": (17, 5), "right_eyebrow": (22, 5), "nose": (27, 9),
                 "left_eye": (36, 6), "right_eye": (42, 6), "mouth": (48, 20)}
#: every part label menpo has written for the 68-point markup -> its iBUG 68 label: the labels of
#: ``face_ibug_68`` / ``ibug_face_68`` (menpo 0.5 on) and those of ``ibug_68_points`` (pybug and
#: menpo up to 0.4: ``chin``, ``leye``, ``reye``, ``leyebrow``, ``reyebrow``, ``nose``, ``mouth``)
MENPO_LABEL_ALIASES = {**{k: k for k in IBUG68_LABELS}, "chin": "jaw", "leyebrow": "left_eyebrow",
                       "reyebrow": "right_eyebrow", "leye": "left_eye", "reye": "right_eye"}
#: labels that hold the whole markup in one (``ibug_68_trimesh``'s ``tri``, the older groups' ``all``)
WHOLE_LABELS = ("all", "tri")
#: menpo's mouths of fewer points -> their Multi-PIE numbers: 18 (the 66- and 49-point markups,
#: without the inner corners 60 and 64) and 17 (``ibug_68_closed_mouth``, without 65-67)
MOUTH_VARIANTS = {18: tuple(range(48, 60)) + (61, 62, 63, 65, 66, 67), 17: tuple(range(48, 65))}


# ----------------------------------------------------------------------------
# checks shared by the readers
# ----------------------------------------------------------------------------
def _coordinate(where: str, value, axis: str) -> float:
    """One finite coordinate from a string or JSON number."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ShapespaceError(f"{where}: {axis} = {value!r} is not a number")
    try:
        x = float(value)
    except ValueError:
        raise ShapespaceError(f"{where}: {axis} = {value!r} is not a number") from None
    if not math.isfinite(x):
        raise ShapespaceError(f"{where}: {axis} is {value!r}, not a finite number")
    return x


def _xyz(where: str, values) -> list:
    """Three finite coordinates."""
    if not isinstance(values, (list, tuple)) or len(values) != 3:
        got = len(values) if isinstance(values, (list, tuple)) else type(values).__name__
        raise ShapespaceError(f"{where}: expected 3 numbers, got {got}")
    return [_coordinate(where, v, a) for v, a in zip(values, "xyz")]


def _finish(path: Path, names: list | None, coords: list, wheres: list):
    """Check emptiness and duplicate names; return (names, (k, 3) array)."""
    if not coords:
        raise ShapespaceError(f"{path}: no landmarks")
    if names is not None:
        seen = {}
        for name, where in zip(names, wheres):
            if not name:
                raise ShapespaceError(f"{where}: empty landmark name")
            if name in seen:
                raise ShapespaceError(f"{where}: duplicate landmark name {name!r}")
            seen[name] = where
    return names, np.array(coords, dtype=np.float64).reshape(-1, 3)


# ----------------------------------------------------------------------------
# text
# ----------------------------------------------------------------------------
def _fields(line: str) -> list:
    """Split a text line on commas if it has any, else on whitespace."""
    line = line.split("#", 1)[0]
    if "," in line:
        return [f.strip() for f in line.split(",")]
    return line.split()


def _is_number(text: str) -> bool:
    """True when ``text`` parses as a float."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_text_landmarks(path: Path):
    """``x y z`` or ``name x y z`` lines; optional header line."""
    names, coords, wheres = [], [], []
    width = None
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        fields = _fields(line)
        if not fields or fields == [""]:
            continue
        where = f"{path} line {lineno}"
        if width is None and len(fields) >= 3 and not any(_is_number(f) for f in fields[-3:]):
            width = 0  # header such as "name,x,y,z"; the next line sets the width
            continue
        if len(fields) not in (3, 4):
            raise ShapespaceError(
                f"{where}: expected 3 numbers (x y z) or a name and 3 numbers, got {len(fields)} fields")
        if not width:
            width = len(fields)
        elif len(fields) != width:
            raise ShapespaceError(
                f"{where}: expected {width} fields like the lines above, got {len(fields)}")
        coords.append(_xyz(where, fields[-3:]))
        if width == 4:
            names.append(fields[0])
        wheres.append(where)
    return _finish(path, names if width == 4 else None, coords, wheres)


# ----------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------
def _json_entry(where: str, entry) -> tuple:
    """(name or None, xyz) from one list entry."""
    if isinstance(entry, (list, tuple)):
        return None, _xyz(where, entry)
    if not isinstance(entry, dict):
        raise ShapespaceError(f"{where}: expected an object or [x, y, z], got {type(entry).__name__}")
    name = entry.get("name", entry.get("id"))          # Scalismo's landmarks: {"id": .., "coordinates": [..]}
    if name is not None:
        name = str(name)
        where = f"{where} ({name!r})"
    if all(k in entry for k in "xyz"):
        return name, [_coordinate(where, entry[k], k) for k in "xyz"]
    for key in ("position", "point", "coordinates", "xyz"):
        if key in entry:
            return name, _xyz(where, entry[key])
    raise ShapespaceError(f"{where}: needs x, y, z (or a 'position' list)")


def _read_json_landmarks(path: Path):
    """Any of the JSON layouts in the module docstring."""
    try:
        obj = json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise ShapespaceError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    if isinstance(obj, dict) and "landmarks" in obj:
        obj = obj["landmarks"]
    names, coords, wheres = [], [], []
    if isinstance(obj, dict):
        for name, value in obj.items():
            where = f"{path}: landmark {name!r}"
            if isinstance(value, dict):
                _, xyz = _json_entry(where, value)
            else:
                xyz = _xyz(where, value)
            names.append(str(name))
            coords.append(xyz)
            wheres.append(where)
        return _finish(path, names, coords, wheres)
    if not isinstance(obj, list):
        raise ShapespaceError(f"{path}: expected a JSON object or list of landmarks")
    for i, entry in enumerate(obj, 1):
        where = f"{path}: landmark {i}"
        name, xyz = _json_entry(where, entry)
        names.append(name)
        coords.append(xyz)
        wheres.append(where)
    named = [n is not None for n in names]
    if any(named) and not all(named):
        i = named.index(False) + 1
        raise ShapespaceError(f"{path}: landmark {i} has no name but others do")
    return _finish(path, names if all(named) and names else None, coords, wheres)


# ----------------------------------------------------------------------------
# MeshLab .pp
# ----------------------------------------------------------------------------
def _read_pp_landmarks(path: Path):
    """Active ``<point>`` elements of a MeshLab picked-points file."""
    try:
        root = ET.fromstring(read_text(path))
    except ET.ParseError as exc:
        line = exc.position[0] if exc.position else "?"
        raise ShapespaceError(f"{path} line {line}: invalid XML ({_one_line(exc)})") from None
    names, coords, wheres = [], [], []
    for i, point in enumerate(root.iter("point"), 1):
        name = point.get("name")
        where = f"{path}: point {i}" + (f" ({name!r})" if name is not None else "")
        if point.get("active", "1").strip() in ("0", "false", "False"):
            continue
        missing = [k for k in "xyz" if point.get(k) is None]
        if missing:
            raise ShapespaceError(f"{where}: missing attribute {missing[0]}")
        coords.append([_coordinate(where, point.get(k), k) for k in "xyz"])
        names.append(name if name is not None else str(i))
        wheres.append(where)
    return _finish(path, names, coords, wheres)


# ----------------------------------------------------------------------------
# menpo LJSON
# ----------------------------------------------------------------------------
def _ljson_point(where: str, value):
    """[x, y, z] or None (a point not annotated)."""
    if isinstance(value, (list, tuple)) and any(v is None for v in value):
        return None
    if isinstance(value, (list, tuple)) and len(value) == 2:
        raise ShapespaceError(f"{where}: 2D point {value!r}: 3D landmarks are needed (menpo3d's, "
                              "not an image's)")
    return _xyz(where, value)


def _ljson_mask(path: Path, label: str, mask, n_points: int) -> list:
    """A label's mask as sorted unique point indices: menpo's index list, or one boolean per point."""
    if not isinstance(mask, list):
        raise ShapespaceError(f"{path}: label {label!r}: mask is {type(mask).__name__}, not a list")
    if mask and all(isinstance(m, bool) for m in mask):
        if len(mask) != n_points:
            raise ShapespaceError(f"{path}: label {label!r}: {len(mask)} mask values for {n_points} points")
        return [i for i, m in enumerate(mask) if m]
    bad = [m for m in mask if isinstance(m, bool) or not isinstance(m, int)]
    if bad:
        raise ShapespaceError(f"{path}: label {label!r}: mask entry {bad[0]!r} is not a point index")
    out = sorted(set(mask))         # menpo's 66- and 49-point mouths list their corners twice
    if out and not (0 <= out[0] and out[-1] < n_points):
        raise ShapespaceError(f"{path}: label {label!r} points outside the {n_points} points")
    return out


def _ljson_group(path: Path, key: str, group) -> tuple[str, list, list]:
    """(name, points, [(label, point indices)]) of one version 2 / 3 group."""
    points = group["landmarks"]["points"]
    if not isinstance(points, list):
        raise ShapespaceError(f"{path}: group {key or 'of the file'}: 'points' is not a list")
    labels = []
    for lb in group.get("labels") or []:
        label = str(lb["label"])
        labels.append((label, _ljson_mask(path, label, lb["mask"], len(points))))
    return key, points, labels


def _ljson_groups(path: Path, obj) -> list:
    """Every landmark group of an LJSON document, any version: [(group name, points, [(label, indices)])]."""
    if not isinstance(obj, dict):
        raise ShapespaceError(f"{path}: expected an LJSON object with 'version'")
    version = obj.get("version")
    try:
        if version == 1:
            points, labels = [], []
            for g in obj["groups"]:
                start = len(points)
                points += [lm["point"] for lm in g["landmarks"]]
                labels.append((str(g["label"]), list(range(start, len(points)))))
            return [("", points, labels)]
        if version == 2:
            return [_ljson_group(path, "", obj)]
        if version == 3:
            groups = obj["groups"]
            if not isinstance(groups, dict) or not groups:
                raise ShapespaceError(f"{path}: LJSON version 3 without groups")
            return [_ljson_group(path, str(k), g) for k, g in groups.items()]
        raise ShapespaceError(f"{path}: LJSON version {version!r} is not 1, 2 or 3")
    except ShapespaceError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        what = repr(exc.args[0]) if isinstance(exc, KeyError) and exc.args else _one_line(exc)
        raise ShapespaceError(f"{path}: not LJSON version {version} (missing or bad {what})") from None


def _part_numbers(path: Path, label: str, count: int) -> list:
    """The Multi-PIE numbers of the points of one part label of menpo's 68-point markup, in order."""
    part = MENPO_LABEL_ALIASES.get(label, label)
    start, full = IBUG68_LABELS[part]
    if count == full:
        return list(range(start, start + full))
    if part == "mouth" and count in MOUTH_VARIANTS:
        return list(MOUTH_VARIANTS[count])
    sizes = f"{full}" + (f" (or {', '.join(str(c) for c in MOUTH_VARIANTS)} in its 66-, 65- and 49-point forms)"
                         if part == "mouth" else "")
    raise ShapespaceError(f"{path}: label {label!r} has {count} points; menpo's iBUG 68 labelling has {sizes}")


def _ljson_names(path: Path, group: str, n_points: int, labels: list) -> list:
    """A name per point (None: in no label), from the labels.

    One point per label names it after the label; menpo's part labels (any
    vocabulary of :data:`MENPO_LABEL_ALIASES`) give the Multi-PIE numbers; a
    label covering the whole markup (``all``, ``tri``) of 68 points, or no
    labels in a group named for the 68 points, numbers the points in order.
    """
    names = [None] * n_points
    if labels and all(len(idx) == 1 for _, idx in labels):
        for label, idx in labels:
            names[idx[0]] = label
        return names
    parts = [(lb, idx) for lb, idx in labels if lb not in WHOLE_LABELS]
    if parts and all(lb in MENPO_LABEL_ALIASES for lb, _ in parts):
        seen = {}
        for label, idx in parts:
            part = MENPO_LABEL_ALIASES[label]
            if part in seen:
                raise ShapespaceError(f"{path}: labels {seen[part]!r} and {label!r} are both menpo's {part!r}")
            seen[part] = label
            for i, number in zip(idx, _part_numbers(path, label, len(idx))):
                if names[i] is not None:
                    raise ShapespaceError(f"{path}: point {i} is in two labels")
                names[i] = str(number)
        return names
    whole = not parts and any(lb in WHOLE_LABELS and len(idx) == n_points for lb, idx in labels)
    if n_points == 68 and (whole or (not labels and "68" in group and "ibug" in group)):
        return [str(i) for i in range(68)]
    older = [lb for lb in MENPO_LABEL_ALIASES if lb not in IBUG68_LABELS]
    raise ShapespaceError(
        f"{path}: cannot tell which landmarks the points are from the labels "
        f"({', '.join(lb for lb, _ in labels) or 'none'}): use menpo's iBUG 68 labels "
        f"({', '.join(IBUG68_LABELS)}, or the older {', '.join(older)}) or one point per label "
        "named after a model landmark")


def _named_group(path: Path, groups: list) -> tuple[list, list]:
    """The (names, points) of the group to read: the only one, or the groups that can be named, if they agree."""
    if len(groups) == 1:
        key, points, labels = groups[0]
        return _ljson_names(path, key, len(points), labels), points
    named, first_error = [], None
    for key, points, labels in groups:
        try:
            named.append((key, _ljson_names(path, key, len(points), labels), points))
        except ShapespaceError as exc:
            first_error = first_error or exc
    if not named:
        raise first_error
    key, names, points = named[0]
    for other, names2, points2 in named[1:]:
        same = {n: p for n, p in zip(names, points) if n} == {n: p for n, p in zip(names2, points2) if n}
        if not same:
            raise ShapespaceError(f"{path}: several landmark groups ({', '.join(g[0] for g in groups)}) "
                                  f"that disagree ({key}, {other}); keep one (e.g. face_ibug_68) in the file")
    return names, points


def _read_ljson_landmarks(path: Path):
    """menpo LJSON: points named by their labels (see the module docstring)."""
    try:
        obj = json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise ShapespaceError(f"{path} line {exc.lineno}: invalid JSON ({exc.msg})") from None
    names, points = _named_group(path, _ljson_groups(path, obj))
    out_names, coords, wheres = [], [], []
    for i, (name, value) in enumerate(zip(names, points)):
        where = f"{path}: point {i}" + (f" ({name!r})" if name else "")
        xyz = _ljson_point(where, value)
        if xyz is None or name is None:
            continue            # not annotated, or in no label
        out_names.append(name)
        coords.append(xyz)
        wheres.append(where)
    return _finish(path, out_names, coords, wheres)


def read_landmarks(path) -> tuple[list[str] | None, np.ndarray]:
    """Read landmarks from ``.pp``, ``.json`` or text (``.csv``, ``.txt``, ...).

    Parameters
    ----------
    path : str or Path
        Landmark file; the format follows the suffix (see module docstring):
        ``.pp``, ``.json``, ``.ljson``, ``.csv`` or ``.txt``.

    Returns
    -------
    names : list of str or None
        Landmark names in file order; ``None`` when the file has none
        (``x y z`` lines, ``[[x, y, z], ...]`` JSON).
    points : ndarray, shape (k, 3), float64
        Landmark positions in file units (normally mm).

    Raises
    ------
    ShapespaceError
        Missing or empty file, wrong column count, non-numeric or non-finite
        coordinate, duplicate or empty names, invalid JSON/XML; the message
        names the file and the line (or the landmark).
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in READ_SUFFIXES:
        raise ShapespaceError(f"{p}: unsupported landmark file type {ext or '(no suffix)'} "
                              f"(supported: {', '.join(READ_SUFFIXES)})")
    p = existing_file(p)
    if ext == ".pp":
        return _read_pp_landmarks(p)
    if ext == ".json":
        return _read_json_landmarks(p)
    if ext == ".ljson":
        return _read_ljson_landmarks(p)
    return _read_text_landmarks(p)


# ----------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------
def _num(x: float) -> str:
    """Shortest text that reads back as the same float."""
    return repr(float(x))


def _checked_input(path: Path, names, points):
    """Validate writer input; return (names or None, (k, 3) array)."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapespaceError(f"{path}: points must be a (k, 3) array ({_one_line(exc)})") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ShapespaceError(f"{path}: points must have shape (k, 3) with k > 0, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ShapespaceError(f"{path}: points contain NaN or infinite values")
    if names is None:
        return None, pts
    names = [str(n) for n in names]
    if len(names) != len(pts):
        raise ShapespaceError(f"{path}: {len(names)} names for {len(pts)} points")
    seen = set()
    for n in names:
        if not n.strip() or any(c in n for c in "\n\r#"):
            raise ShapespaceError(f"{path}: landmark name {n!r} is empty or has '#'/a line break")
        if n in seen:
            raise ShapespaceError(f"{path}: duplicate landmark name {n!r}")
        seen.add(n)
    return names, pts


def _text_lines(path: Path, names, pts, sep: str) -> str:
    """CSV (``sep=','``, header when named) or whitespace text."""
    bad = "," if sep == "," else " \t"
    if names is not None:
        for n in names:
            if (any(c in n for c in bad) or n != n.strip() or n.splitlines() != [n]
                    or (sep != "," and n.split() != [n])):   # the reader splits lines and blanks so
                raise ShapespaceError(f"{path}: landmark name {n!r} cannot be written to {path.suffix}")
    rows = [sep.join(_num(v) for v in p) for p in pts]
    if names is not None:
        rows = [f"{n}{sep}{r}" for n, r in zip(names, rows)]
        if sep == ",":
            rows.insert(0, "name,x,y,z")
    return "\n".join(rows) + "\n"


def _pp_text(names, pts) -> str:
    """MeshLab picked-points XML."""
    names = names if names is not None else [str(i) for i in range(1, len(pts) + 1)]
    lines = ["<!DOCTYPE PickedPoints>", "<PickedPoints>", " <DocumentData>",
             '  <DataFileName name=""/>', '  <templateName name=""/>', " </DocumentData>"]
    for n, p in zip(names, pts):
        lines.append(f' <point x="{_num(p[0])}" y="{_num(p[1])}" z="{_num(p[2])}" '
                     f'active="1" name={quoteattr(n)}/>')
    lines.append("</PickedPoints>")
    return "\n".join(lines) + "\n"


def _json_text(names, pts) -> str:
    """``{"landmarks": [...]}`` with named objects or bare [x, y, z] lists."""
    if names is None:
        entries = [[float(v) for v in p] for p in pts]
    else:
        entries = [{"name": n, "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
                   for n, p in zip(names, pts)]
    return json.dumps({"landmarks": entries}, indent=1) + "\n"


def write_landmarks(path, names, points) -> None:
    """Write landmarks; the format follows the suffix. Atomic.

    Parameters
    ----------
    path : str or Path
        ``.pp`` (MeshLab), ``.json``, ``.csv`` (``name,x,y,z`` with a header,
        or ``x,y,z`` lines when unnamed) or ``.txt`` (``[name] x y z``).
    names : sequence of str or None
        One unique name per point, or None (``.pp`` then numbers them 1..k).
    points : array_like, shape (k, 3)
        Finite positions (mm).

    Raises
    ------
    ShapespaceError
        Unknown suffix, bad shapes, NaN, duplicate names, names that the
        format cannot hold, unwritable destination.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in LANDMARK_SUFFIXES:
        raise ShapespaceError(
            f"{p}: unknown landmark format {ext or '(no suffix)'!r} (use {', '.join(LANDMARK_SUFFIXES)})")
    names, pts = _checked_input(p, names, points)
    if ext == ".pp":
        text = _pp_text(names, pts)
    elif ext == ".json":
        text = _json_text(names, pts)
    else:
        text = _text_lines(p, names, pts, "," if ext == ".csv" else " ")
    write_bytes_atomic(p, text.encode("utf-8"))
