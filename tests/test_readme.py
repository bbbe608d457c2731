"""The README and docs/ as written: the Python example runs, every command parses (and the cheap
ones run), every relative link resolves."""
import os
import re
import shlex
from pathlib import Path

import pytest

from conftest import DATA, shared_data

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
#: the other documents whose links are checked
LINKED = [README, *DOCS, ROOT / "blender_addon" / "README.md", ROOT / "meshlab_plugin" / "README.md"]

#: options whose value is a file or folder the command writes
OUTPUT_OPTIONS = {"-o", "--output", "--out", "--report", "--json", "--figure", "--params",
                  "--template-output", "--head", "--ply-prefix"}
#: commands cheap enough to run for real (seconds each)
RUN = {("demo",), ("train",), ("fit",), ("info",), ("sample",), ("export",), ("models", "list")}
#: commands of the real-data run, against a local server of ICT-FaceKit's upstream layout (tests/ict_upstream.py)
SERVED = {("models", "download")}


def _sh_commands(path: Path) -> list[str]:
    """Each ``shapespace ...`` command line of the ``sh`` blocks of ``path``, continuations joined."""
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", path.read_text(), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            if line.strip().startswith("shapespace "):
                lines.append(line.strip())
    return lines


def _argv(line: str) -> list[str]:
    return shlex.split(line, comments=True)[1:]


def _subcommand(argv: list[str]) -> tuple:
    words = [a for a in argv if not a.startswith("-")]
    return tuple(words[:2]) if words[:1] == ["models"] else tuple(words[:1])


def _parse(line: str):
    from shapespace.cli import build_parser
    try:
        return build_parser().parse_args(_argv(line))
    except SystemExit as exc:
        pytest.fail(f"does not parse (exit status {exc.code}): {line}")


def _inputs_and_outputs(argv: list[str]) -> tuple[list[str], list[str]]:
    """The path-like arguments a command reads, and those it writes."""
    inputs, outputs = [], []
    for prev, arg in zip([None, *argv], argv):
        if arg.startswith("-"):
            continue
        if prev in OUTPUT_OPTIONS:
            outputs.append(arg)
        elif "/" in arg or re.search(r"\.\w{2,4}$", arg):
            inputs.append(arg)
    return inputs, outputs


def _localise(argv: list[str]) -> list[str]:
    """The repository's sample paths and the shared data made absolute (the commands run elsewhere)."""
    out = []
    for arg in argv:
        if arg.startswith("samples/"):
            arg = str(ROOT / arg)
        elif arg.startswith("../shared/"):
            arg = str(DATA.parent / arg[len("../shared/"):])
        out.append(arg)
    return out


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_parses(doc):
    """Every ``shapespace`` line of the document's sh blocks is accepted by the real parser."""
    lines = _sh_commands(doc)
    if doc == README:
        assert len(lines) >= 8, lines
    for line in lines:
        _parse(line)


def _run_readme_commands(tmp_path, monkeypatch, real_data: bool, url=None) -> list[str]:
    """Run, in order and in ``tmp_path``, the README's cheap commands whose inputs exist.

    ``real_data`` picks those that read ``../shared`` (or what such a command wrote); otherwise
    the others. Returns the lines run."""
    from shapespace.cli import main
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SHAPESPACE_HOME", str(tmp_path / "store"))
    made, ran = set(), []
    for line in _sh_commands(README):
        argv = _argv(line)
        inputs, outputs = _inputs_and_outputs(argv)
        shared = any(a.startswith("../shared/") for a in argv) or any(a in made for a in inputs)
        shared = shared or _subcommand(argv) in SERVED
        if _subcommand(argv) not in RUN | SERVED or shared != real_data:
            continue
        argv = _localise(argv)
        if not all(Path(a).exists() for a in _inputs_and_outputs(argv)[0]):
            continue                       # a placeholder input (scan.obj): parsed, not run
        argv += ["--url", url] if _subcommand(argv) in SERVED else []
        assert main(argv) == 0, f"failed: {line}"
        for out in outputs:
            assert (tmp_path / out).exists(), f"{line}: wrote no {out}"
        if shared:
            made.update(outputs)
        ran.append(line)
    return ran


def test_readme_commands_run(tmp_path, monkeypatch):
    """The first-fit commands (demo, train, fit, info on the samples) run and write what they say."""
    ran = _run_readme_commands(tmp_path, monkeypatch, real_data=False)
    assert {_subcommand(_argv(line)) for line in ran} >= {("demo",), ("train",), ("fit",), ("info",),
                                                           ("models", "list")}, ran
    assert (tmp_path / "demo").is_dir() and (tmp_path / "fit.json").is_file()


@pytest.mark.data
def test_readme_real_data_commands_run(tmp_path, tmp_path_factory, monkeypatch):
    """The README's commands on ``../shared/data`` run (skipped without it, failed under CI); ``models
    download`` fetches every pinned file from a local server (the served files' own pins: see ict_upstream)."""
    from ict_upstream import layout_manifest, serve, upstream_layout
    from shapespace.store import download as dl
    shared_data("ict-facekit", "ict_narrow_face_mm.npz")
    shared_data("scans", "meshmonk", "DemoFace_10K.obj")
    root = upstream_layout(tmp_path_factory.getbasetemp())
    monkeypatch.setattr(dl, "FILES", layout_manifest(root))
    url, log, stop = serve(root)
    try:
        ran = _run_readme_commands(tmp_path, monkeypatch, real_data=True, url=url)
    finally:
        stop()
    assert ("models", "download") in [_subcommand(_argv(line)) for line in ran] and len(log) == 161, ran
    assert [_subcommand(_argv(line)) for line in ran].count(("fit",)) >= 3, ran
    assert (tmp_path / "demoface_fit.json").is_file() and (tmp_path / "fran_fit.ply").is_file()


def test_command_table_has_every_command():
    """The README's command table has a line for each command of the parser."""
    from shapespace.cli import build_parser
    parser = build_parser()
    commands = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    table = [line for line in README.read_text().splitlines() if line.startswith("| `shapespace ")]
    for name in commands:
        assert [line for line in table if line.startswith(f"| `shapespace {name} ")], name


def test_readme_length():
    assert len(README.read_text().splitlines()) <= 300


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _prose(text: str) -> str:
    """The Markdown without its fenced code blocks and inline code."""
    return re.sub(r"`[^`\n]*`", "", re.sub(r"```.*?```", "", text, flags=re.S))


def _anchors(path: Path) -> set[str]:
    return {_slug(h) for h in re.findall(r"^#+ (.*)$", _prose(path.read_text()), re.M)}


@pytest.mark.parametrize("doc", LINKED, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc):
    """Every relative link names a file that exists, and its #anchor a heading of that file."""
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", _prose(doc.read_text())):
        if re.match(r"[a-z]+:", target):
            continue                       # https:, mailto:
        name, _, anchor = target.partition("#")
        path = (doc.parent / name).resolve() if name else doc
        if not path.exists():
            broken.append(target)
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            broken.append(target)
    assert not broken, f"{doc.relative_to(ROOT)}: broken links {broken}"


def test_docs_pages():
    names = {p.name for p in DOCS}
    assert {"README.md", "method.md", "performance.md", "heads.md", "batch.md", "blender.md",
            "meshlab.md", "units-and-formats.md"} <= names
    index = (ROOT / "docs" / "README.md").read_text()
    assert all(f"]({n})" in index for n in names - {"README.md"}), "docs/README.md links every page"


def test_readme_python_example(tmp_path, monkeypatch):
    text = README.read_text()
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    code = code.replace('"samples/', f'"{ROOT}/samples/')
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert (tmp_path / "fit.ply").is_file() and (tmp_path / "fit.json").is_file()
    assert scope["result"].distance_stats()["median"] < 2.0


def test_readme_test_command_is_the_ci_command():
    readme = README.read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "python -m pytest -q" in readme and "python -m pytest -q" in ci


def test_apt_commands_work_as_root_and_as_a_user():
    """No bare 'sudo apt-get' (a root container has no sudo): the README's prefix picks sudo only for a user."""
    import importlib.util
    import subprocess
    # the plugin helper's own module, without the package (whose import loads pymeshlab)
    spec = importlib.util.spec_from_file_location("_shapespace_meshlab_plugin",
                                                  ROOT / "meshlab_plugin" / "shapespace_meshlab" / "_plugin.py")
    plugin = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plugin)
    APT_COMMAND = plugin.APT_COMMAND
    prefix = '$([ "$(id -u)" = 0 ] || echo sudo) apt-get'
    for doc in (README, ROOT / "docs" / "meshlab.md", ROOT / "meshlab_plugin" / "README.md"):
        text = doc.read_text()
        assert not re.search(r"(^|[\s`])sudo apt-get", text), doc
        assert prefix in text, doc
    assert APT_COMMAND.startswith(prefix)
    if os.getuid() == 0:                   # as root the prefix expands to nothing
        out = subprocess.run(["sh", "-c", prefix.replace("apt-get", "echo ran")], capture_output=True, text=True)
        assert out.returncode == 0 and out.stdout.strip() == "ran", out.stderr
