"""The one build step pyproject.toml cannot declare: the MeshLab plugin's C++ sources in the wheel.

``shapespace_meshlab`` (``meshlab_plugin/shapespace_meshlab``) builds the C++
plugin from the files beside it in a checkout (``meshlab_plugin/CMakeLists.txt``,
``src/``, ...), which lie outside the package folder. A wheel carries a copy of
them in ``shapespace_meshlab/cpp/`` (``shapespace_meshlab._plugin.source_dir``
looks there second), so that ``python -m shapespace_meshlab build`` works from an
installed wheel too. Everything else is in pyproject.toml; an editable install
copies nothing (the sources are beside the package already).
"""
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
#: the plugin's sources, relative to meshlab_plugin/ (also listed in MANIFEST.in, for the sdist)
PLUGIN_SOURCES = ("CMakeLists.txt", "LICENSE", "src/*.cpp", "src/*.h", "tests/*.cpp", "packaging/*.in")
PLUGIN_COPY = Path("shapespace_meshlab") / "cpp"


def plugin_sources() -> list[Path]:
    """The plugin's source files, relative to ``meshlab_plugin/``, sorted."""
    base = ROOT / "meshlab_plugin"
    return sorted({p.relative_to(base) for pattern in PLUGIN_SOURCES for p in base.glob(pattern) if p.is_file()})


class BuildPyWithPluginSources(build_py):
    """``build_py`` that also copies the plugin's sources into ``shapespace_meshlab/cpp/``."""

    def _mapping(self) -> dict[str, str]:
        if getattr(self, "editable_mode", False):
            return {}
        return {str(Path(self.build_lib) / PLUGIN_COPY / rel): str(ROOT / "meshlab_plugin" / rel)
                for rel in plugin_sources()}

    def run(self):
        super().run()
        for dest, src in self._mapping().items():
            self.mkpath(str(Path(dest).parent))
            self.copy_file(src, dest, preserve_mode=False)

    def get_outputs(self, include_bytecode=True):
        return super().get_outputs(include_bytecode) + list(self._mapping())

    def get_output_mapping(self):
        return {**super().get_output_mapping(), **self._mapping()}


setup(cmdclass={"build_py": BuildPyWithPluginSources})
