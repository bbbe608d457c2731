"""A fitted sequence in Blender: the neutral head with an action on its shape keys, a keyframe per frame.

The fit is the core's (:func:`shapespace.batch.sequence.fit_sequence`: one
identity, an expression per frame); this module puts its result into
Blender data: the head object (``ops.create_head_object``) and one action
whose keyframes are the frames' expression weights at the scene's frame
rate (frame ``i`` of the sequence at scene frame ``frame_start + i``),
linear between keyframes as in the GLB's animation.
"""
import bpy
import numpy as np

from . import convert
from .ops import create_head_object


def set_frame_rate(scene, fps: float) -> None:
    """The scene's frame rate to ``fps`` (Blender keeps an integer ``fps`` and a divisor ``fps_base``)."""
    whole = max(1, int(round(fps)))
    scene.render.fps = whole
    scene.render.fps_base = whole / float(fps)


def animate_shape_keys(obj, animation: dict, fps: float, frame_start: int = 1):
    """Keyframe ``obj``'s shape keys with an animation's weights; returns the action.

    Parameters
    ----------
    obj : bpy.types.Object
        A mesh object with the shape keys ``animation["names"]``.
    animation : dict
        ``times`` (F,) seconds, ``weights`` (F, E), ``names`` (E)
        (:func:`shapespace.fitting.sequence.animation`).
    fps : float
        The sequence's frames per second: the time ``t`` is scene frame
        ``frame_start + round(t * fps)``.
    frame_start : int
        The scene frame of the sequence's frame 0.
    """
    blocks = obj.data.shape_keys.key_blocks
    names = list(animation["names"])
    missing = [n for n in names if n not in blocks]
    if missing:
        raise convert.AddonError(f"{obj.name}: no shape key {missing[0]!r} for the sequence's weights")
    frames = frame_start + np.rint(np.asarray(animation["times"], dtype=np.float64) * fps).astype(int)
    weights = np.asarray(animation["weights"], dtype=np.float64)
    prefs = bpy.context.preferences.edit
    interpolation = prefs.keyframe_new_interpolation_type
    prefs.keyframe_new_interpolation_type = "LINEAR"          # as the GLB's sampler
    try:
        for j, name in enumerate(names):
            block = blocks[name]
            for frame, w in zip(frames, weights[:, j]):
                block.value = float(w)
                block.keyframe_insert("value", frame=int(frame))
    finally:
        prefs.keyframe_new_interpolation_type = interpolation
    action = obj.data.shape_keys.animation_data.action
    action.name = f"{obj.name} sequence"
    scene = bpy.context.scene
    set_frame_rate(scene, fps)
    scene.frame_start, scene.frame_end = int(frames.min()), int(frames.max())
    scene.frame_set(int(frames.min()))
    return action


def create_sequence_head(context, head, animation: dict, fps: float, name: str, collection=None):
    """The sequence's head object ``<name>_head`` (scan frame: one Blender unit per scan unit) with its action.

    Parameters
    ----------
    head : shapespace.head.mesh.Head
        The neutral frame's head (its identity is every frame's).
    animation : dict
        The frames' weights (:func:`shapespace.fitting.sequence.animation`).
    fps : float
    name : str
        What the object is named after (the sequence).
    collection : bpy.types.Collection, optional
        Default: the scene's collection.
    """
    collection = collection or context.scene.collection
    obj = create_head_object(context, convert.head_output(head, 1.0), name, np.eye(4), collection)
    animate_shape_keys(obj, animation, fps)
    obj["sequence_fps"] = float(fps)
    obj["sequence_frames"] = len(animation["times"])
    return obj
