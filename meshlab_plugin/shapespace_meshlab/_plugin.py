"""Find, build, load and install the shapespace MeshLab filter plugin.

No pymeshlab import at module level: building only needs to know where the
installed pymeshlab keeps its libraries (``pymeshlab/lib``), and ``fit`` to a
MeshLab project needs no pymeshlab at all.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import inspect
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

PLUGIN_FILE = "libfilter_shapespace.so"
LOADER_TEST_FILE = "shapespace_plugin_loader_test"
PYMESHLAB_VERSION = "2025.7.post1"
DEBIAN_PACKAGES = "qtbase5-dev libqt5opengl5-dev libglew-dev libeigen3-dev"
#: works as root (a container without sudo) and as a user with sudo
APT_COMMAND = f'$([ "$(id -u)" = 0 ] || echo sudo) apt-get install -y cmake g++ {DEBIAN_PACKAGES}'

#: the fit filter's parameters that are core options (:mod:`shapespace.options`), each with
#: MeshLab's value for "not given" where the core's default is None (max_level -1: all levels)
FIT_OPTION_PARAMETERS = {"model_landmarks": "", "tau": None, "box": None, "max_level": -1,
                         "samples": None, "expression": "auto", "units": "auto", "head": None,
                         "head_expression": None}


def meshlab_default(name: str):
    """The fit filter's default of a core option (:mod:`shapespace.options`), as the plugin declares it."""
    from shapespace.options import FitOptions, HeadOptions
    opt = (HeadOptions if name in HeadOptions.names() else FitOptions).get(name)
    default = opt.default_for("meshlab")
    return FIT_OPTION_PARAMETERS[name] if default is None else default


def _fit_parameters() -> dict:
    """The fit filter's parameters in the plugin's order; the core's options take the core's defaults."""
    core = {name: meshlab_default(name) for name in FIT_OPTION_PARAMETERS}
    return dict(model="", alignment="automatic", landmarks="", model_landmarks=core["model_landmarks"],
                tau=core["tau"], box=core["box"], max_level=core["max_level"], samples=core["samples"],
                expression=core["expression"], units=core["units"], report="", head=core["head"],
                head_expression=core["head_expression"], python="")


#: The filters, with their Python parameters and defaults (as the plugin declares them).
FILTERS = {
    "fit_statistical_shape_model": _fit_parameters(),
    "generate_statistical_shape_model_sample": dict(model="", seed=0, sigma=1.0, python=""),
    "train_statistical_shape_model": dict(
        output="", kind="global", components=0, base="5x7", levels=6, python=""),
}

_DOCS = {
    "fit_statistical_shape_model": (
        "Fit a shapespace model to the current layer; adds the layer '<layer> fit' (vertex "
        "quality = distance to the scan in mm, vertex colours = error colour map, in the scan's "
        "frame and units) and makes it current. alignment: 'automatic', 'landmarks' (needs "
        "landmarks: a MeshLab .pp picked-points file with the model's landmark names, or "
        "CSV/JSON/TXT) or 'none'; units: 'auto', 'mm', 'cm' or 'm'; max_level -1 = all levels; "
        "report: also save the JSON report there. expression: 'auto' (the core's default: "
        "none), 'fit' (the scan's expression with the identity: models with expression shapes) or 'none'; the weights are in the report "
        "(expression_weights). head: also add the layer '<layer> head', the fit completed to the "
        "model's whole head (per-wedge UVs; the scan's colours as textures: its vertex colours, or "
        "the layer's texture through its UVs, as the command line bakes an OBJ's map_Kd); "
        "head_expression: 'fitted' (the scan's expression applied, the default) or 'neutral'. "
        "A layer that is itself a fit is refused: "
        "select the scan again (ms.set_current_mesh(id)) before the next fit. "
        "Returns {'median_distance_mm', 'mean_distance_mm', 'max_distance_mm', "
        "'std_distance_mm' (NaN: no value), 'coverage', 'energy', 'seconds', 'scale_to_mm', "
        "'vertices', 'quality' ('ok' or 'poor fit: <reasons>'), 'quality_ok', 'quality_reasons', "
        "'expression_weights' (name -> weight, when the expression was fitted); with "
        "head: 'head_vertices', 'head_textures', 'scan_textures' (the layer's textures baked)}."),
    "generate_statistical_shape_model_sample": (
        "Add a layer with a face of the model: the mean face (sigma=0) or a random one "
        "(parameters ~ N(0, (sigma * sigma_i)^2), seed). Returns {'vertices'}."),
    "train_statistical_shape_model": (
        "Train a model from all visible layers with the current layer's topology and write "
        "it to output (.npz); kind 'global' (PCA, components 0 = default) or 'wavelet' (base "
        "'WxH', levels). Returns {'shapes', 'vertices', 'parameters', 'compactness', "
        "'components'} (global) or {..., 'grid_rows', 'grid_cols', 'levels'} (wavelet)."),
}


class PluginError(RuntimeError):
    """The plugin cannot be found, built, loaded or installed (one-line message)."""


# ---------------------------------------------------------------------------
# where things are
# ---------------------------------------------------------------------------
def source_dir() -> Path:
    """The plugin's C++ sources (``meshlab_plugin/`` in a checkout; ``cpp/`` in a wheel, see setup.py)."""
    here = Path(__file__).resolve().parent.parent
    for folder in (here, Path(__file__).resolve().parent / "cpp"):
        if (folder / "CMakeLists.txt").is_file() and (folder / "src" / "filter_shapespace.cpp").is_file():
            return folder
    raise PluginError(
        f"the plugin's C++ sources are not next to the package ({here}): install shapespace "
        "from a source checkout (pip install -e '.[meshlab]')")


def pymeshlab_dir() -> Path:
    """The installed pymeshlab package folder (without importing it)."""
    spec = importlib.util.find_spec("pymeshlab")
    if spec is None or not spec.submodule_search_locations:
        raise PluginError(f"pymeshlab is not installed: pip install pymeshlab=={PYMESHLAB_VERSION} "
                          "(or pip install -e '.[meshlab]')")
    return Path(list(spec.submodule_search_locations)[0])


def pymeshlab_version() -> str:
    try:
        return importlib.metadata.version("pymeshlab")
    except importlib.metadata.PackageNotFoundError:
        raise PluginError("pymeshlab is not installed") from None


def _variant(precision: str) -> tuple[str, str]:
    """(MESHLAB_VERSION, MESHLAB_SCALAR) of a host build."""
    if precision == "double":
        return "2025.07d", "double"
    if precision == "float":
        return "2025.07", "float"
    raise PluginError(f"precision must be double or float, got {precision!r}")


def plugin_dir(precision: str = "double") -> Path:
    """Where the plugin of a precision is built.

    Inside the active virtual environment (``<venv>/share/shapespace_meshlab/<tag>``),
    else ``~/.cache/shapespace_meshlab/<tag>``. The tag is
    ``pymeshlab-<version>-double`` for the double build (one per pymeshlab;
    ``$SHAPESPACE_MESHLAB_PLUGIN_DIR`` moves it) and
    ``meshlab-gui-2025.07-float`` for the float build (for the MeshLab GUI).
    """
    env = os.environ.get("SHAPESPACE_MESHLAB_PLUGIN_DIR")
    if env and precision == "double":
        return Path(env).expanduser().resolve()
    if precision == "float":
        tag = f"meshlab-gui-{_variant(precision)[0]}-float"
    else:
        try:
            tag = f"pymeshlab-{pymeshlab_version()}-{precision}"
        except PluginError:
            tag = f"no-pymeshlab-{precision}"
    if sys.prefix != sys.base_prefix:
        return Path(sys.prefix) / "share" / "shapespace_meshlab" / tag
    return Path.home() / ".cache" / "shapespace_meshlab" / tag


def _sources_hash() -> str:
    src = source_dir()
    h = hashlib.sha256()
    for p in sorted([src / "CMakeLists.txt", *(src / "src").glob("*"), *(src / "tests").glob("*.cpp")]):
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()[:16]


def find_plugin(precision: str = "double") -> Path | None:
    """The built plugin for the installed pymeshlab, or None (missing or built from older sources)."""
    folder = plugin_dir(precision)
    so = folder / PLUGIN_FILE
    stamp = folder / "sources.sha256"
    if not so.is_file():
        return None
    try:
        if stamp.read_text().strip() != _sources_hash():
            return None
    except (OSError, PluginError):
        pass  # no sources to compare with (or no stamp): use what is there
    return so


def loader_test_program(precision: str = "double") -> Path | None:
    p = plugin_dir(precision) / LOADER_TEST_FILE
    return p if p.is_file() else None


# ---------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------
def _meshlab_headers(meshlab_source: str | os.PathLike | None) -> tuple[Path, Path]:
    """(folder holding ``common/``, vcglib folder) from a vendor tree or a MeshLab clone."""
    candidates = []
    if meshlab_source:
        candidates.append(Path(meshlab_source).expanduser())
    elif os.environ.get("SHAPESPACE_MESHLAB_SOURCE"):
        candidates.append(Path(os.environ["SHAPESPACE_MESHLAB_SOURCE"]).expanduser())
    else:
        repo = source_dir().parent
        candidates.append(repo.parent / "shared" / "vendor" / "meshlab-2025.07")
    for c in candidates:
        layouts = [(c / "meshlab" / "src", c / "vcglib"),           # shapespace's vendor layout
                   (c / "src", c / "src" / "vcglib"),                # a MeshLab clone with submodules
                   (c / "src", c.parent / "vcglib")]
        for inc, vcg in layouts:
            if (inc / "common" / "plugins" / "interfaces" / "filter_plugin.h").is_file() \
                    and (vcg / "vcg" / "complex" / "complex.h").is_file():
                return inc.resolve(), vcg.resolve()
    raise PluginError(
        f"no MeshLab 2025.07 headers at {candidates[0]}: give --meshlab-source DIR (a MeshLab "
        "clone at the commit pymeshlab was built from, with its vcglib submodule) or set "
        "SHAPESPACE_MESHLAB_SOURCE")


def _run(cmd: list[str], log) -> None:
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if log is not None:
        log.write(proc.stdout)
    if proc.returncode != 0:
        tail = "\n".join(proc.stdout.strip().splitlines()[-25:])
        hint = ""
        if "Qt5" in proc.stdout or "Eigen3" in proc.stdout or "glew" in proc.stdout.lower():
            hint = f"\n(build dependencies missing? {APT_COMMAND})"
        raise PluginError(f"{cmd[0]} failed ({proc.returncode}):\n{tail}{hint}")


def _host_lib_dir(precision: str, meshlab_lib_dir, meshlab_source, gui_cache, jobs: int,
                  verbose: bool) -> Path:
    """The folder with the host's ``libmeshlab-common.so`` that the plugin links."""
    if meshlab_lib_dir:
        lib = Path(meshlab_lib_dir).expanduser().resolve()
    elif precision == "double":
        lib = pymeshlab_dir() / "lib"
        if not (lib / "libmeshlab-common.so").is_file():
            raise PluginError(f"no libmeshlab-common.so in {lib}: is pymeshlab {PYMESHLAB_VERSION} installed?")
    else:
        from .gui import build_gui, find_gui, gui_cache_dir
        if find_gui(gui_cache) is None:
            print(f"shapespace_meshlab: building MeshLab {_variant(precision)[0]}'s GUI from source into "
                  f"{gui_cache or gui_cache_dir()} (once; about 5 minutes on 2 cores)", file=sys.stderr)
        lib = build_gui(meshlab_source, cache=gui_cache, jobs=jobs, verbose=verbose).lib_dir
    if not (lib / "libmeshlab-common.so").is_file():
        raise PluginError(f"no libmeshlab-common.so in {lib}: give the folder of the MeshLab that will "
                          "load the plugin (--meshlab-lib-dir)")
    return lib


def build_plugin(meshlab_source=None, precision: str = "double", jobs: int = 2,
                 build_dir=None, verbose: bool = False, meshlab_lib_dir=None, gui_cache=None) -> Path:
    """Configure and build the plugin and its loader test for one host.

    ``double`` (the default) links pymeshlab's ``libmeshlab-common`` and Qt;
    ``float`` links the single-precision MeshLab GUI's own
    ``libmeshlab-common`` and the system's Qt it was built with (the GUI is
    built from source first, once, by :func:`shapespace_meshlab.gui.build_gui`
    into ``gui_cache``), nothing of pymeshlab's. ``meshlab_lib_dir`` links
    another host's folder instead. Both link with ``--no-undefined``: every
    symbol the plugin uses is in the host's libraries.

    Returns the path of ``libfilter_shapespace.so`` in :func:`plugin_dir`.
    """
    if shutil.which("cmake") is None:
        raise PluginError(f"cmake not found: {APT_COMMAND}")
    src = source_dir()
    version, scalar = _variant(precision)
    inc, vcg = _meshlab_headers(meshlab_source)
    lib = _host_lib_dir(precision, meshlab_lib_dir, meshlab_source, gui_cache, jobs, verbose)
    out = plugin_dir(precision)
    bdir = Path(build_dir) if build_dir else out / "build"
    bdir.mkdir(parents=True, exist_ok=True)
    log = sys.stderr if verbose else None
    t0 = time.perf_counter()
    _run(["cmake", "-S", str(src), "-B", str(bdir), "-DCMAKE_BUILD_TYPE=Release",
          f"-DMESHLAB_LIB_DIR={lib}", f"-DMESHLAB_INCLUDE_DIR={inc}", f"-DVCGLIB_DIR={vcg}",
          f"-DMESHLAB_VERSION={version}", f"-DMESHLAB_SCALAR={scalar}",
          "-DSHAPESPACE_NO_UNDEFINED=ON", "-DSHAPESPACE_BUILD_LOADER_TEST=ON"], log)
    _run(["cmake", "--build", str(bdir), "-j", str(jobs)], log)
    out.mkdir(parents=True, exist_ok=True)
    so = out / PLUGIN_FILE
    tmp = out / (PLUGIN_FILE + ".tmp")
    shutil.copy2(bdir / PLUGIN_FILE, tmp)
    os.replace(tmp, so)  # never a half-copied plugin
    shutil.copy2(bdir / LOADER_TEST_FILE, out / LOADER_TEST_FILE)
    (out / "sources.sha256").write_text(_sources_hash() + "\n")
    (out / "host_lib_dir.txt").write_text(f"{lib}\n")
    (out / "build_seconds.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")
    return so


# ---------------------------------------------------------------------------
# load into pymeshlab
# ---------------------------------------------------------------------------
def _signature(name: str) -> inspect.Signature:
    params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_ONLY)]
    params += [inspect.Parameter(k, inspect.Parameter.KEYWORD_ONLY, default=v)
               for k, v in FILTERS[name].items()]
    return inspect.Signature(params)


def load(build: bool | None = None, precision: str = "double") -> Path:
    """Load the plugin into pymeshlab and bind its filters as ``MeshSet`` methods.

    Sets ``SHAPESPACE_PYTHON`` to this interpreter (the plugin runs the core
    with it). Builds the plugin first when it is missing or out of date,
    unless ``build`` is False (default: True, or ``$SHAPESPACE_MESHLAB_AUTOBUILD``
    when set to 0/1). Returns the plugin's path.
    """
    try:
        import pymeshlab
    except ImportError as exc:
        raise PluginError(f"pymeshlab is not installed ({exc}): pip install -e '.[meshlab]'") from None
    os.environ["SHAPESPACE_PYTHON"] = sys.executable
    if build is None:
        build = os.environ.get("SHAPESPACE_MESHLAB_AUTOBUILD", "1") != "0"
    so = find_plugin(precision)
    if so is None:
        if not build:
            raise PluginError(f"the shapespace MeshLab plugin is not built (looked in "
                              f"{plugin_dir(precision)}): python -m shapespace_meshlab build")
        print("shapespace_meshlab: building the MeshLab plugin (once per pymeshlab, about 30 s)",
              file=sys.stderr)
        so = build_plugin(precision=precision)
    names = set(pymeshlab.filter_list())
    if not set(FILTERS) <= names:
        try:
            pymeshlab.load_plugin(str(so))
        except pymeshlab.PyMeshLabException as exc:
            raise PluginError(f"pymeshlab cannot load {so}: {exc}") from None
    _guard_failed_filters(pymeshlab)
    for name in FILTERS:
        fn = pymeshlab.bind_function(name)
        if name == "fit_statistical_shape_model":
            fn = _with_quality_text(fn)
        fn.__doc__ = _DOCS[name]
        fn.__signature__ = _signature(name)
        setattr(pymeshlab.MeshSet, name, fn)
    return so


def _with_quality_text(fit):
    """The fit filter, returning also the verdict in words (``quality``) and ``expression_weights``
    (name -> weight, when the scan's expression was fitted): pymeshlab returns numbers only.

    The filter saves its report where ``report`` says (a temporary file when
    not given); the verdict's reasons are read from it.
    """
    import json
    import tempfile

    def fit_statistical_shape_model(self, **kwargs):
        given = kwargs.get("report") or ""
        with tempfile.TemporaryDirectory(prefix="shapespace-meshlab-") as tmp:
            path = given or os.path.join(tmp, "fit.json")
            out = fit(self, **dict(kwargs, report=path)) or {}
            try:
                report = json.loads(Path(path).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                report = {}
        quality = report.get("quality") or {}
        reasons = quality.get("reasons") or []
        out["quality"] = "poor fit: " + "; ".join(reasons) if quality.get("verdict") == "poor" else "ok"
        if report.get("expression_weights"):
            out["expression_weights"] = dict(report["expression_weights"])
        return out

    return fit_statistical_shape_model


def _guard_failed_filters(pymeshlab) -> None:
    """Work around a pymeshlab bug: after a filter fails, the next mesh loaded into a new MeshSet may crash.

    pymeshlab 2025.7 (upstream issues PyMeshLab#384 and #399) keeps state
    pointing at the MeshSet whose filter raised; once that MeshSet is gone,
    the next ``load_new_mesh`` in any MeshSet can segfault. Any filter that
    then succeeds clears it. So when one of our filters raises, a measuring
    filter runs on a private one-triangle MeshSet (the user's MeshSet is not
    touched) before the exception goes on to the caller.
    """
    cls = pymeshlab.MeshSet
    if getattr(cls.apply_filter, "_shapespace_guard", False):
        return
    original = cls.apply_filter

    def apply_filter(self, filter_name, **kwargs):
        try:
            return original(self, filter_name, **kwargs)
        except pymeshlab.PyMeshLabException:
            if filter_name in FILTERS:
                _clear_failed_filter_state(pymeshlab)
            raise

    apply_filter._shapespace_guard = True
    apply_filter.__doc__ = original.__doc__
    cls.apply_filter = apply_filter


def _clear_failed_filter_state(pymeshlab) -> None:
    import numpy as np
    scratch = pymeshlab.MeshSet()
    scratch.add_mesh(pymeshlab.Mesh(vertex_matrix=np.eye(3), face_matrix=np.array([[0, 1, 2]], np.int32)))
    scratch.apply_filter("get_topological_measures")


# ---------------------------------------------------------------------------
# MeshLab GUI
# ---------------------------------------------------------------------------
def gui_plugin_dir(precision: str = "double") -> Path:
    """MeshLab 2025.07's extra plugins folder (Help > Plugin Info > Load Plugins copies there)."""
    version, _ = _variant(precision)
    flavour = "MeshLab_64bit_dp" if precision == "double" else "MeshLab_64bit_fp"
    base = Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share"))
    return base / "VCG" / flavour / "MeshLabExtraPlugins" / version


def install_gui(target=None, precision: str = "float", build: bool = True, plugin=None) -> Path:
    """Check that the plugin loads in MeshLab, then copy it into the GUI's extra plugins folder.

    Parameters
    ----------
    target : path-like, optional
        The folder (default :func:`gui_plugin_dir` of ``precision``).
    precision : {'float', 'double'}
        The MeshLab it is for: ``float`` (the MeshLab 2025.07 download, the
        default) or ``double`` (MeshLab2025.07d).
    build : bool
        Build the plugin when it is missing or out of date.
    plugin : path-like, optional
        A plugin file to install instead of the one built here (e.g. from a
        release archive).

    The plugin is first loaded by MeshLab's PluginManager in a process of its
    own (:func:`shapespace_meshlab.gui.check_plugin_loads`); one that does not
    load is not installed (:class:`PluginError`), since MeshLab would not start
    with it. Also writes ``shapespace_python.txt`` beside it with this
    interpreter, which the plugin uses when neither its ``python`` parameter
    nor ``SHAPESPACE_PYTHON`` is set (a GUI started from the desktop has no venv).
    Returns the installed copy.
    """
    from .gui import check_plugin_loads

    if plugin is not None:
        so = Path(plugin).expanduser()
        if not so.is_file():
            raise PluginError(f"no plugin file {so}")
        if loader_test_program(precision) is None and build:
            build_plugin(precision=precision)  # the loader that checks it
    else:
        so = find_plugin(precision)
        if so is None:
            if not build:
                raise PluginError(f"the plugin is not built: python -m shapespace_meshlab build "
                                  f"--precision {precision}")
            so = build_plugin(precision=precision)
    try:
        check_plugin_loads(so, precision)
    except PluginError as exc:
        raise PluginError(f"{exc}; not installed (MeshLab would not start with it)") from None
    dest_dir = Path(target).expanduser() if target else gui_plugin_dir(precision)
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / PLUGIN_FILE
    tmp = dest_dir / (PLUGIN_FILE + ".tmp")
    shutil.copy2(so, tmp)
    os.replace(tmp, dest)
    (dest_dir / "shapespace_python.txt").write_text(sys.executable + "\n")
    return dest
