"""Settings: the scene's ``scene.shapespace`` PropertyGroup and the fit operator's own properties.

Both are built from one table, so the operator takes the same names as the
scene settings; an operator property that is given overrides the scene's.
The fit's own options (tau, box, ...) are made from the core's option records
(:mod:`shapespace.options`, which imports no numpy): label, tooltip, default,
bounds.
"""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       StringProperty)
from shapespace.options import FitOptions, HeadOptions

from . import convert
from .convert import ALIGNMENT_ITEMS, DEFAULT_ERROR_RANGE_MM, UNIT_ITEMS

#: the core's options the panel shows, as properties of the same names
OPTION_SETTINGS = ("tau", "box", "max_level", "samples", "head", "arkit")
#: settings shared by the scene and the fit operator, in panel order
FIT_SETTINGS = ("model_path", "alignment", "units", "tau", "box", "max_level", "samples",
                "shape_keys", "error_range", "head", "arkit")
#: an exclusive lower bound (tau > 0) as a property's minimum
ABOVE_STEP = 1e-3
#: a property's value for "none given" (``max_level``: -1 = all levels)
UNSET_INT = -1


def core_option(name):
    """The :class:`shapespace.options.Option` called ``name`` (fit or head)."""
    cls = HeadOptions if name in HeadOptions.names() else FitOptions
    return cls.get(name)


def option_property(opt, **opts):
    """A bpy property made from a core option: label, help, Blender's default, lower bound, slider end.

    An optional integer (``max_level``, None: all levels) takes
    :data:`UNSET_INT` for None.
    """
    default = opt.default_for("blender")
    text = opt.help[:1].upper() + opt.help[1:]
    if opt.kind is bool:
        return BoolProperty(name=opt.label, description=text, default=bool(default), **opts)
    bounds = {}
    if opt.low is not None:
        bounds["min"] = opt.low
    elif opt.above is not None:
        bounds["min"] = opt.above + ABOVE_STEP
    if opt.soft_max is not None:
        bounds["soft_max"] = opt.soft_max
    if opt.kind is float:
        return FloatProperty(name=opt.label, description=text, default=float(default), **bounds, **opts)
    if opt.kind is int:
        if default is None:
            default, bounds["min"] = UNSET_INT, UNSET_INT
            text += f"; {UNSET_INT}: all"
        return IntProperty(name=opt.label, description=text, default=int(default),
                           **{k: int(v) for k, v in bounds.items()}, **opts)
    raise TypeError(f"no Blender property for the option {opt.name} ({opt.kind.__name__})")


def fit_annotations(operator: bool) -> dict:
    """bpy property definitions of :data:`FIT_SETTINGS` (operator ones are not remembered)."""
    opts = {"options": {"SKIP_SAVE"}} if operator else {}
    core = {name: option_property(core_option(name), **opts) for name in OPTION_SETTINGS}
    own = {
        "model_path": StringProperty(
            name="Model", description="Shape model file (.npz) from 'shapespace train' or 'Train from selected', "
            "or the name of a stored model (e.g. ict-local, from the drop-down)",
            subtype="FILE_PATH", default="", **opts),
        "alignment": EnumProperty(
            name="Alignment", description="Initial alignment of the model onto the scan",
            items=ALIGNMENT_ITEMS, default="LANDMARKS_OR_AUTO", **opts),
        "units": EnumProperty(
            name="Scan units", description="Length unit of the scan's Blender coordinates",
            items=UNIT_ITEMS, default="AUTO", **opts),
        "shape_keys": IntProperty(
            name="Shape keys", description="Global model: the fitted face's leading components as shape "
            "keys (value 1 = +1 standard deviation); 0 for none",
            default=10, min=0, soft_max=50, **opts),
        "error_range": FloatProperty(
            name="Colour range (mm)", description="Distance shown as full red in the error colours",
            default=DEFAULT_ERROR_RANGE_MM, min=1e-3, soft_max=50.0, **opts),
    }
    return {name: core[name] if name in core else own[name] for name in FIT_SETTINGS}


_STORED_ITEMS = []          # Blender needs the enum item strings kept alive


def _stored_items(self, context):
    """Drop-down of the bundled and stored models (the first entry: the model file of the field)."""
    try:
        models = convert.stored_models()
    except Exception:          # no core, unreadable store: only the file entry
        models = []
    _STORED_ITEMS[:] = [("FILE", "Model file", "The model file chosen in the field", "FILE", 0)] + [
        (m.name, m.label, f"{m.kind} model{' with head' if m.head else ''} ({m.path})", "MESH_DATA", i + 1)
        for i, m in enumerate(models)]
    return _STORED_ITEMS


def _stored_get(self):
    for item in _stored_items(self, None):
        if item[0] == self.model_path:
            return item[4]
    return 0


def _stored_set(self, value):
    for item in _stored_items(self, None):
        if item[4] == value and item[0] != "FILE":
            self.model_path = item[0]


def _legend_color(i):
    return FloatVectorProperty(name=f"Legend {i}", subtype="COLOR_GAMMA", size=3, min=0.0, max=1.0,
                               default=(0.5, 0.5, 0.5))


class ShapespaceSettings(bpy.types.PropertyGroup):
    """Shape Space settings of a scene (saved with the .blend)."""

    __annotations__ = dict(
        fit_annotations(operator=False),
        stored_model=EnumProperty(name="Stored model", description="A model bundled with the extension or "
                                  "in the shapespace store ('shapespace models build'): sets the model to its name",
                                  items=_stored_items, get=_stored_get, set=_stored_set),
        # training and samples
        train_kind=EnumProperty(name="Kind", description="Model to train from the selected meshes",
                                items=(("PCA", "Global PCA", "One PCA of all vertices"),
                                       ("WAVELET", "Wavelet PCA", "Local model: PCA per wavelet coefficient")),
                                default="PCA"),
        train_components=IntProperty(name="Components", description="Global PCA: components kept "
                                     "(at most the number of meshes - 1)", default=20, min=1),
        train_levels=IntProperty(name="Levels", description="Wavelet PCA: levels of the grid", default=4,
                                 min=1, max=8),
        train_output=StringProperty(name="Save as", description="Model file written by 'Train from selected'",
                                    subtype="FILE_PATH", default="//shapespace_model.npz"),
        sample_seed=IntProperty(name="Seed", description="Random face: seed", default=0, min=0),
        sample_sigma=FloatProperty(name="Sigma", description="Random face: scale of the standard deviations",
                                   default=1.0, min=0.0, soft_max=3.0),
        # what the panel shows about the model (filled by the operators, not typed by users)
        model_info=StringProperty(name="Model info", default=""),
        model_info_path=StringProperty(name="Model info path", default=""),
        # the last fit
        last_object=StringProperty(name="Last fit", default=""),
        last_median=FloatProperty(name="Median (mm)", default=0.0),
        last_max=FloatProperty(name="Max (mm)", default=0.0),
        last_coverage=FloatProperty(name="Coverage", description="Share of model vertices within tau of the scan",
                                    default=0.0, subtype="FACTOR"),
        last_time=FloatProperty(name="Time (s)", default=0.0),
        last_alignment=StringProperty(name="Alignment used", default=""),
        last_units=StringProperty(name="Detected units", default=""),
        last_units_inferred=BoolProperty(name="Units inferred", default=False),
        last_quality=StringProperty(name="Fit quality", description="The fit-quality verdict: ok, or "
                                    "poor fit and why", default=""),
        legend0=_legend_color(0), legend1=_legend_color(1), legend2=_legend_color(2),
        legend3=_legend_color(3), legend4=_legend_color(4),
    )


CLASSES = (ShapespaceSettings,)
