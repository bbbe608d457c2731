"""The core's layout rules: no host import in the core, and no core module imports the command line."""
import ast
import re
import shutil
import subprocess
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
    written |= set(re.findall(r"""(?:save|save_ply|save_report|save_current_mesh)\("([\w.]+)"\)""", python))
    written |= {d + "/" for d in re.findall(r"--out (report_quick|report_full|rep|fits|modes)\b", blocks)}
    assert {"ict_pca.npz", "ict_wavelet.npz", "demoface_fit.ply", "demoface_fit.json", "fit.ply"} <= written
    proc = subprocess.run(["git", "check-ignore", "--no-index", *sorted(written)], cwd=root,
                          capture_output=True, text=True)
    ignored = set(proc.stdout.split())
    assert ignored == written, f"not ignored by git: {sorted(written - ignored)}"
