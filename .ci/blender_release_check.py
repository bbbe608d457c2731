"""A release's Linux Blender zip installed into pip's bpy, as a user installs it: PYTHON .ci/blender_release_check.py ZIP

Run with the bpy interpreter (.ci-venv-np1) and ``BLENDER_USER_RESOURCES`` set to an empty
folder (.ci/run does both). Installs ZIP with ``bpy.ops.extensions.package_install_files``
(enabled on install), then checks: the add-on is enabled, its operators are registered, the
wheels listed in the zip's manifest were installed into the extension's site-packages (and
shapespace is imported from there, not from an install beside bpy), and,
for a ``-with-models`` zip, the panel's drop-down offers the bundled models. Disables the
add-on before exit (a bpy process that ends with registered classes hangs). Prints what it
found as JSON; exit status 1 and ``blender_release_check: FAIL: ...`` lines when a check failed.
"""
import bpy  # first: importing other binary modules before bpy can break it

import json
import sys
import tomllib
import zipfile
from importlib import import_module
from pathlib import Path

MODULE = "bl_ext.user_default.shapespace"
OPERATORS = ("fit_model", "read_model", "train_from_selected", "add_sample")


def _registered(op: str) -> bool:
    """Whether ``bpy.ops.shapespace.<op>`` is a registered operator (its RNA type exists)."""
    try:
        getattr(bpy.ops.shapespace, op).get_rna_type()
    except (AttributeError, KeyError):
        return False
    return True


def check(zip_path: Path) -> tuple[dict, list[str]]:
    import addon_utils
    facts, problems = {"zip": zip_path.name}, []
    with zipfile.ZipFile(zip_path) as zf:
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
        bundled = sorted(Path(n).stem for n in zf.namelist() if n.startswith("models/") and n.endswith(".npz"))
    result = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default",
                                                      enable_on_install=True)
    facts["install"] = sorted(result)
    facts["enabled"] = bool(addon_utils.check(MODULE)[1])
    if not facts["enabled"]:
        problems.append(f"{MODULE} is not enabled after installing {zip_path.name}")
    facts["operators"] = [op for op in OPERATORS if _registered(op)]
    if facts["operators"] != list(OPERATORS):
        problems.append(f"operators registered: {facts['operators']}, expected {list(OPERATORS)}")
    site = Path(bpy.utils.user_resource("EXTENSIONS", path=".local")) / "lib" / \
        f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    wheels = [Path(w).name.split("-")[0].lower() for w in manifest.get("wheels", [])]
    facts["wheels"] = wheels
    installed = {p.name.split("-")[0].lower() for p in site.glob("*.dist-info")} if site.is_dir() else set()
    missing = [w for w in wheels if w not in installed]
    if missing:
        problems.append(f"wheels of the manifest not installed into {site}: {missing}")
    import shapespace
    facts["shapespace_from"] = str(Path(shapespace.__file__).parent)
    if site.resolve() not in Path(shapespace.__file__).resolve().parents:
        problems.append(f"the add-on imports shapespace from {facts['shapespace_from']}, not the zip's wheel in {site}")
    if bundled:
        scene = bpy.context.scene.shapespace
        props = import_module(type(scene).__module__)
        facts["dropdown"] = [item[0] for item in props._stored_items(scene, bpy.context)]
        absent = [m for m in bundled if m not in facts["dropdown"]]
        if absent:
            problems.append(f"bundled models {absent} not in the panel's drop-down {facts['dropdown']}")
    facts["bundled_models"] = bundled
    return facts, problems


def main() -> int:
    import addon_utils
    zip_path = Path(sys.argv[-1]).resolve()
    try:
        facts, problems = check(zip_path)
    except Exception as exc:  # noqa: BLE001  (reported, then the add-on is disabled)
        facts, problems = {"zip": zip_path.name}, [f"{type(exc).__name__}: {exc}"]
    finally:
        for mod in [m.__name__ for m in addon_utils.modules() if m.__name__.endswith(".shapespace")]:
            addon_utils.disable(mod)
    print(json.dumps(facts))
    for p in problems:
        print(f"blender_release_check: FAIL: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
