"""The fit's options have one home (shapespace.options); every front end is made from it or checked against it.

The command line (``fit``, ``batch``), ``fit_many``, the Blender add-on's
properties, its batch script and the MeshLab filter's Python side are
generated from the :class:`~shapespace.options.Option` records; the C++
plugin keeps its literals, and its defaults are compared with the records
here. The Blender files are loaded with a stand-in ``bpy`` (recording the
properties made), the MeshLab ones by file, so that nothing here needs a host.
"""
import importlib.util
import inspect
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from conftest import err_line
from shapespace.cli import build_parser, main
from shapespace.errors import ShapespaceError
from shapespace.options import FitOptions, HeadOptions

ROOT = Path(__file__).resolve().parents[1]
CPP = ROOT / "meshlab_plugin" / "src" / "filter_shapespace.cpp"
ADDON = ROOT / "blender_addon"
MESHLAB = ROOT / "meshlab_plugin" / "shapespace_meshlab"
ALL = FitOptions.options() + HeadOptions.options()


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _value(opt, front_end="cli"):
    """The option's default as ``Option.check`` gives it."""
    return opt.check(opt.default_for(front_end))


# ------------------------------------------------------------------ the home
def test_options_import_without_numpy():
    """shapespace.options (and the errors it raises) need no numpy: hosts and parsers import it first."""
    code = ("import sys, types; sys.modules['numpy'] = None; "
            f"pkg = types.ModuleType('shapespace'); pkg.__path__ = [{str(ROOT / 'core' / 'shapespace')!r}]; "
            "sys.modules['shapespace'] = pkg; "
            "import shapespace.options as o; print(len(o.FitOptions.options()))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and int(proc.stdout) == len(FitOptions.names()), proc.stderr


def test_defaults_validate_and_errors_name_the_option():
    assert FitOptions().validate() == FitOptions() and HeadOptions().validate() == HeadOptions()
    with pytest.raises(ShapespaceError, match=r"^--tau must be > 0 mm, got 0.0$"):
        FitOptions(tau=0).validate(shown=lambda o: o.flag)
    with pytest.raises(ShapespaceError, match=r"^samples must be >= 2, got 1$"):
        FitOptions(samples=1).validate()
    assert FitOptions(model_landmarks="a, b,c").validate().model_landmarks == ("a", "b", "c")


def test_argv_round_trips_through_the_command_line():
    """Option.argv (the MeshLab project's command line) gives back each value through the parser."""
    values = dict(tau=7.25, box=2.0, max_level=3, samples=9, units="cm", model_landmarks=("nose_tip", "chin"),
                  refine=True, detail=False, start="mean", seed=4, gauss_newton=0, max_evals=12, gaussian=0.5,
                  align="none", arkit=True, texture=False, texture_size=512)
    argv = ["fit", "m.npz", "s.ply", "-o", "o.ply"]
    for opt in ALL:
        if opt.name in values:
            argv += opt.argv(values[opt.name])
    args = build_parser().parse_args(argv)
    got = {**FitOptions.from_args(args).validate().as_dict(), **HeadOptions.from_args(args).validate().as_dict()}
    assert {k: got[k] for k in values} == values
    assert FitOptions.get("tau").argv(None) == [] and FitOptions.get("model_landmarks").argv("") == []


# ------------------------------------------------------------ command line
@pytest.mark.parametrize("command", ["fit", "batch"])
def test_command_line_defaults_are_the_options(command):
    argv = [command, "m.npz", "s.ply"] + (["-o", "o.ply"] if command == "fit" else ["--out", "o"])
    args = build_parser().parse_args(argv)
    for opt in ALL:
        if opt.cli:
            assert opt.check(getattr(args, opt.name)) == _value(opt), opt.name
        else:
            assert opt.name not in vars(args) or opt.name == "head", opt.name
    switched = build_parser().parse_args(argv + ["--no-detail", "--no-texture", "--refine", "--arkit"])
    assert not switched.detail and not switched.texture and switched.refine and switched.arkit


def test_fit_checks_the_options_once_naming_the_flag(cli_models, tmp_path, capsys):
    pca, wav = map(str, cli_models)
    scan = tmp_path / "s.xyz"
    np.savetxt(scan, np.random.default_rng(0).normal(size=(300, 3)) * 50)
    base = ["fit", pca, str(scan), "--align", "none", "-o", str(tmp_path / "o.ply")]
    for extra, msg in ((["--tau", "0"], "--tau must be > 0 mm, got 0.0"),
                       (["--box", "-1"], "--box must be > 0, got -1.0"),
                       (["--samples", "1"], "--samples must be >= 2, got 1"),
                       (["--texture-size", "0"], "--texture-size must be >= 1 px, got 0"),
                       (["--max-level", "1"], "--max-level applies to wavelet models only")):
        assert main(base + extra) == 1
        assert msg in err_line(capsys), extra
    assert not (tmp_path / "o.ply").exists()


def test_batch_and_fit_many_take_the_options():
    from shapespace.batch import fit_many
    from shapespace.batch.run import FIT_OPTIONS
    assert FIT_OPTIONS == FitOptions.names() + HeadOptions.names()
    with pytest.raises(ShapespaceError, match="tau must be > 0 mm"):
        list(fit_many("unused.npz", ["s.ply"], workers=0, tau=-1.0))
    with pytest.raises(TypeError, match="unexpected options output"):
        list(fit_many("unused.npz", ["s.ply"], workers=0, output="x.ply"))


# ------------------------------------------------------------------ MeshLab
def _cpp_fit_defaults() -> dict:
    """The fit filter's parameter defaults as the C++ plugin declares them: name -> Python value."""
    text = CPP.read_text()
    names = dict(re.findall(r'const char\* (P_\w+) = "(\w+)";', text))
    body = text[text.index("case FP_FIT:", text.index("initParameterList")):]
    body = body[:body.index("break;")]
    out = {}
    for kind, const, literal in re.findall(r"Rich(Float|Int|Bool|String)\((P_\w+), ([^,]+),", body):
        value = {"Float": float, "Int": int, "Bool": lambda s: s == "true",
                 "String": lambda s: s.strip('"')}[kind](literal.strip())
        out[names[const]] = value
    return out


def test_cpp_plugin_defaults_are_the_options():
    cpp = _cpp_fit_defaults()
    assert {"tau", "box", "max_level", "samples", "head", "model_landmarks"} <= set(cpp), cpp
    assert cpp["tau"] == FitOptions.tau and cpp["box"] == FitOptions.box and cpp["samples"] == FitOptions.samples
    assert FitOptions.max_level is None and cpp["max_level"] == -1           # -1: all levels
    assert cpp["model_landmarks"] == "" and FitOptions.model_landmarks is None
    assert cpp["head"] == HeadOptions.get("head").default_for("meshlab")
    text = CPP.read_text()
    for name in ("tau", "box", "samples"):      # the help texts say the same default
        default = getattr(FitOptions, name)
        assert f"Default: {int(default) if float(default).is_integer() else default}" in text, name
    # every flag the plugin passes to `shapespace fit` is one the command line has
    call = text[text.index('QStringList args = {"fit"'):]
    flags = set(re.findall(r'"(--[a-z][a-z-]*)"', call[:call.index("runCore(")]))
    known = {a for action in build_parser()._subparsers._group_actions[0].choices["fit"]._actions
             for a in action.option_strings}
    assert flags and flags <= known, flags - known


def test_meshlab_python_tables_are_the_options():
    plugin = _load(MESHLAB / "_plugin.py", "shapespace_options_test_plugin")
    fit = plugin.FILTERS["fit_statistical_shape_model"]
    cpp = _cpp_fit_defaults()
    assert {k: fit[k] for k in cpp} == cpp
    for name in plugin.FIT_OPTION_PARAMETERS:
        opt = (HeadOptions if name in HeadOptions.names() else FitOptions).get(name)
        default = opt.default_for("meshlab")
        assert fit[name] == (plugin.FIT_OPTION_PARAMETERS[name] if default is None else default)
    project = _load(MESHLAB / "project.py", "shapespace_options_test_project")
    sig = inspect.signature(project.fit_to_project).parameters
    for name in project.FIT_OPTIONS:
        assert sig[name].default == getattr(FitOptions, name), name
    proc = subprocess.run([sys.executable, "-m", "shapespace_meshlab", "fit", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0 and "(default: 10.0 mm)" in " ".join(proc.stdout.split()), proc.stderr


# ------------------------------------------------------------------ Blender
class _Prop:
    """What a stand-in bpy.props function was called with."""

    def __init__(self, kind, **kw):
        self.kind, self.kw = kind, kw


@pytest.fixture
def fake_bpy(monkeypatch):
    """A stand-in ``bpy`` module: its property functions record their arguments."""
    bpy = types.ModuleType("bpy")
    props = types.ModuleType("bpy.props")
    for kind in ("Bool", "Enum", "Float", "FloatVector", "Int", "String", "Pointer"):
        setattr(props, f"{kind}Property", lambda kind=kind, **kw: _Prop(kind, **kw))
    bpy.props = props
    bpy.types = types.SimpleNamespace(PropertyGroup=object, Operator=object, Panel=object, Object=object)
    monkeypatch.setitem(sys.modules, "bpy", bpy)
    monkeypatch.setitem(sys.modules, "bpy.props", props)
    return bpy


def test_blender_properties_are_the_options(fake_bpy, monkeypatch):
    pkg = types.ModuleType("shapespace_options_test_addon")
    pkg.__path__ = [str(ADDON)]
    monkeypatch.setitem(sys.modules, pkg.__name__, pkg)
    _load(ADDON / "convert.py", f"{pkg.__name__}.convert")
    props = _load(ADDON / "props.py", f"{pkg.__name__}.props")
    table = props.fit_annotations(operator=False)
    assert set(props.OPTION_SETTINGS) <= set(props.FIT_SETTINGS) == set(table)
    for name in props.OPTION_SETTINGS:
        opt, prop = props.core_option(name), table[name]
        assert prop.kw["name"] == opt.label and prop.kw["description"].lower().startswith(opt.help[:20].lower())
        default = opt.default_for("blender")
        assert prop.kw["default"] == (-1 if default is None else default), name
        if opt.soft_max is not None:
            assert prop.kw["soft_max"] == opt.soft_max
    assert table["tau"].kw["min"] > 0 and table["max_level"].kw["min"] == -1 and table["samples"].kw["min"] == 2
    assert table["head"].kw["default"] is True                       # Blender's own default (host_default)
    assert "SKIP_SAVE" in props.fit_annotations(operator=True)["tau"].kw["options"]


def test_blender_fit_points_and_batch_script_defaults(fake_bpy):
    convert = _load(ADDON / "convert.py", "shapespace_options_test_convert")
    sig = inspect.signature(convert.fit_points).parameters
    for name in ("tau", "box", "samples"):
        assert sig[name].default == getattr(FitOptions, name)
    assert sig["max_level"].default == -1 and sig["head"].default is HeadOptions.head
    batch = _load(ADDON / "batch.py", "shapespace_options_test_blender_batch")
    args = batch.parse_args(["--model", "m.npz", "--out", "o", "scan.ply"])
    assert (args.tau, args.box, args.samples, args.max_level) == (FitOptions.tau, FitOptions.box,
                                                                  FitOptions.samples, None)
    assert batch.parse_args(["--", "--model", "m", "--out", "o", "--max-level", "-1", "s"]).max_level == -1
