"""The core's layout rules.

No host import in the core, no core module imports the command line, no two
units of the core (its first-level packages and top-level modules) import
each other, and the start of the command line loads only what a command needs.
"""
import ast
import json
import re
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "core" / "shapespace"


def _imports(path: Path):
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    parts = list(path.relative_to(CORE.parent).with_suffix("").parts)
    package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod
            for alias in node.names:
                yield f"{mod}.{alias.name}"


def _core_modules():
    return [p for p in CORE.rglob("*.py") if "cli" not in p.relative_to(CORE).parts[:1]
            and p.name != "__main__.py"]


def test_no_core_module_imports_the_command_line():
    offenders = {str(p.relative_to(CORE)): m for p in _core_modules() for m in _imports(p)
                 if m == "shapespace.cli" or m.startswith("shapespace.cli.")}
    assert not offenders, offenders


def test_no_host_import_in_the_core():
    offenders = {str(p.relative_to(CORE)): m for p in CORE.rglob("*.py") for m in _imports(p)
                 if m.split(".")[0] in ("bpy", "pymeshlab", "bmesh", "mathutils")}
    assert not offenders, offenders


def test_the_command_line_is_one_package():
    assert (CORE / "cli" / "__init__.py").is_file()
    assert not (CORE / "cli.py").exists() and not (CORE / "fitting" / "cli.py").exists()


def test_readme_example_outputs_are_ignored_by_git():
    """Models, fits and reports the README's and docs/' commands write at the repository root are git-ignored."""
    root = CORE.parents[1]
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    readme = "\n".join(p.read_text() for p in [root / "README.md", *sorted((root / "docs").glob("*.md"))])
    blocks = "\n".join(re.findall(r"```sh\n(.*?)```", readme, re.S))
    written = set(re.findall(r"(?:-o|--report|--json|--figure|--head|--params|--template-output) "
                             r"([\w.]+\.(?:npz|ply|json|png|obj|off|stl|mlp|glb))\b", blocks))
    python = "\n".join(re.findall(r"```python\n(.*?)```", readme, re.S))
    written |= set(re.findall(r"""(?:save|save_ply|save_report|save_current_mesh|save_model)\((?:\w+, )?"([\w.]+)"\)""",
                              python))
    written |= {d + "/" for d in re.findall(r"--out (report_quick|report_full|rep|fits|modes)\b", blocks)}
    assert {"ict_pca.npz", "ict_wavelet.npz", "demoface_fit.ply", "demoface_fit.json", "fit.ply"} <= written
    proc = subprocess.run(["git", "check-ignore", "--no-index", *sorted(written)], cwd=root,
                          capture_output=True, text=True)
    ignored = set(proc.stdout.split())
    assert ignored == written, f"not ignored by git: {sorted(written - ignored)}"


# ---------------------------------------------------------------------------
# floors: no two units import each other
# ---------------------------------------------------------------------------
def _units() -> set:
    """The core's units: its first-level packages and top-level modules (``fitting``, ``synth``, ``demo``)."""
    packages = {p.name for p in CORE.iterdir() if (p / "__init__.py").is_file()}
    modules = {p.stem for p in CORE.glob("*.py") if p.stem not in ("__init__", "__main__")}
    return packages | modules


def _unit_imports() -> dict:
    """unit -> {imported unit -> ["path:line", ...]}, for every import, those inside functions too."""
    units = _units()
    found = defaultdict(lambda: defaultdict(list))
    for path in CORE.rglob("*.py"):
        rel = path.relative_to(CORE)
        unit = rel.parts[0].removesuffix(".py")
        if unit not in units:
            continue
        parts = list(path.relative_to(CORE.parent).with_suffix("").parts)
        package = parts[:-1]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                names = [mod] + [f"{mod}.{a.name}" for a in node.names]     # from . import synth
            else:
                continue
            for name in names:
                q = name.split(".")
                if q[0] == "shapespace" and len(q) > 1 and q[1] in units and q[1] != unit:
                    found[unit][q[1]].append(f"{rel.as_posix()}:{node.lineno}")
    return found


def test_the_unit_imports_see_relative_and_function_level_imports():
    deps = _unit_imports()
    assert "synth" in deps["data"]              # from . import synthetic -> ..synth.generator
    assert "store" in deps["cli"]               # inside the command functions
    assert {"errors"} <= set(deps["threads"])


def test_no_two_units_of_the_core_import_each_other():
    deps = _unit_imports()
    pairs = sorted({tuple(sorted((a, b))) for a in deps for b in deps[a] if a in deps.get(b, {})})
    detail = [f"{a} <-> {b}: {a} -> {b} at {sorted(set(deps[a][b]))[:4]}, {b} -> {a} at {sorted(set(deps[b][a]))[:4]}"
              for a, b in pairs]
    assert not pairs, "\n".join(detail)


def _cycle(deps: dict):
    """One import cycle among the units (a list of units, first == last), or None: a depth-first search."""
    state, stack = {}, []

    def visit(unit):
        state[unit] = "open"
        stack.append(unit)
        for dep in sorted(deps.get(unit, {})):
            if state.get(dep) == "open":
                return stack[stack.index(dep):] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        state[unit] = "done"
        stack.pop()
        return None

    for unit in sorted(deps):
        if unit not in state:
            found = visit(unit)
            if found:
                return found
    return None


def test_cycle_search_finds_a_cycle_of_three():
    assert _cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b": 1}, "b": {"c": 1}}) is None


def test_the_units_of_the_core_are_floors():
    """No import cycle of any length: the units can be laid out as floors that import downwards only."""
    deps = _unit_imports()
    cycle = _cycle(deps)
    where = [f"{a} -> {b} at {sorted(set(deps[a][b]))[:3]}" for a, b in zip(cycle, cycle[1:])] if cycle else []
    assert cycle is None, "\n".join(where)


# ---------------------------------------------------------------------------
# start-up: what the light commands import (sys.modules after them, not timings)
# ---------------------------------------------------------------------------
_LOADED = """
import json, sys
{run}
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & {{"numpy", "scipy"}})))
"""


def _heavy_modules(run: str, env=None) -> list:
    """Which of numpy and scipy a fresh interpreter has loaded after ``run``."""
    proc = subprocess.run([sys.executable, "-c", _LOADED.format(run=run)], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _cli(argv) -> str:
    return ("import contextlib, io\nfrom shapespace.cli import main\n"
            f"with contextlib.redirect_stdout(io.StringIO()):\n    assert main({argv!r}) == 0")


def test_import_shapespace_loads_no_numpy():
    assert _heavy_modules("import shapespace\nshapespace.__version__, shapespace.ShapespaceError") == []


def test_help_loads_no_numpy():
    run = ("import contextlib, io, runpy\nsys.argv = ['shapespace', '--help']\n"
           "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
           "    runpy.run_module('shapespace', run_name='__main__')")
    assert _heavy_modules(run) == []
    assert _heavy_modules(_cli([])) == []


def test_models_list_and_info_of_a_global_model_load_no_scipy(tmp_path):
    import os

    import shapespace
    (tmp_path / "models").mkdir()
    model = shapespace.PCAModel(n_components=4).fit(shapespace.load_training_set("synthetic:6"))
    shapespace.save_model(model, tmp_path / "models" / "tiny.npz")
    env = {**os.environ, "SHAPESPACE_HOME": str(tmp_path)}
    assert "scipy" not in _heavy_modules(_cli(["models", "list"]), env)
    assert "scipy" not in _heavy_modules(_cli(["info", "tiny"]), env)                    # a store name
    assert "scipy" not in _heavy_modules(_cli(["info", str(tmp_path / "models" / "tiny.npz"), "--json"]), env)
