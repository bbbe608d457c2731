"""What the bpy check scripts share: write the facts file after disabling the installed extension.

Imported by the check scripts, which run as scripts in their own bpy
process (their folder is first on ``sys.path``).
"""
import json


def finish(facts: dict, out, name: str = "facts.json") -> None:
    """Disable every installed ``*.shapespace`` add-on, then write ``facts`` to ``out / name``."""
    import addon_utils
    for mod in [m.__name__ for m in addon_utils.modules() if m.__name__.endswith(".shapespace")]:
        addon_utils.disable(mod)
    (out / name).write_text(json.dumps(facts, indent=1, default=str))
