"""Run inside a bpy interpreter by tests/test_blender_sequence.py: a sequence's .blend, as an artist opens it.

    python check_sequence.py BLEND FACTS.json

Opens the .blend that ``blender_addon/batch.py --sequence`` saved (no add-on
needed: it is plain Blender data) and writes what it holds: the head
objects, the scene's frame rate and range, the shape keys' action and, at
every scene frame, every shape key's value.
"""
import bpy  # first: importing other binary modules before bpy can break it

import json
import sys
import traceback
from pathlib import Path

facts = {}
try:
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    scene = bpy.context.scene
    heads = [o for o in bpy.data.objects if o.name.endswith("_head")]
    facts["heads"] = [o.name for o in heads]
    head = heads[0]
    keys = head.data.shape_keys
    anim = keys.animation_data
    facts["action"] = anim.action.name if anim is not None and anim.action is not None else None
    facts["fps"] = scene.render.fps / scene.render.fps_base
    facts["frame_range"] = [scene.frame_start, scene.frame_end]
    facts["shape_keys"] = [k.name for k in keys.key_blocks]
    facts["sequence_fps"] = head.get("sequence_fps")
    values = {}
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        values[str(frame)] = {k.name: k.value for k in keys.key_blocks if k.name != "Basis"}
    facts["values"] = values
    facts["vertices"] = len(head.data.vertices)
except Exception:
    facts["crash"] = traceback.format_exc()
Path(sys.argv[2]).write_text(json.dumps(facts))
