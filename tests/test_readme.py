"""The README's Python example runs as written."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_python_example(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    code = code.replace('"samples/', f'"{ROOT}/samples/')
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert (tmp_path / "fit.ply").is_file() and (tmp_path / "fit.json").is_file()
    assert scope["result"].distance_stats()["median"] < 2.0


def test_readme_test_command_is_the_ci_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "python -m pytest -q" in readme and "python -m pytest -q" in ci


def test_apt_commands_work_as_root_and_as_a_user():
    """No bare 'sudo apt-get' (a root container has no sudo): the README's prefix picks sudo only for a user."""
    import importlib.util
    import os
    import subprocess
    # the plugin helper's own module, without the package (whose import loads pymeshlab)
    spec = importlib.util.spec_from_file_location("_shapespace_meshlab_plugin",
                                                  ROOT / "meshlab_plugin" / "shapespace_meshlab" / "_plugin.py")
    plugin = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plugin)
    APT_COMMAND = plugin.APT_COMMAND
    prefix = '$([ "$(id -u)" = 0 ] || echo sudo) apt-get'
    for doc in (ROOT / "README.md", ROOT / "meshlab_plugin" / "README.md"):
        text = doc.read_text()
        assert not re.search(r"(^|[\s`])sudo apt-get", text), doc
        assert prefix in text, doc
    assert APT_COMMAND.startswith(prefix)
    if os.getuid() == 0:                   # as root the prefix expands to nothing
        out = subprocess.run(["sh", "-c", prefix.replace("apt-get", "echo ran")], capture_output=True, text=True)
        assert out.returncode == 0 and out.stdout.strip() == "ran", out.stderr
