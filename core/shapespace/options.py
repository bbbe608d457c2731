"""The fit's options, each declared once: default, range, unit and help text.

:class:`FitOptions` (the shape fit) and :class:`HeadOptions` (the whole-head
outputs) are the single home of every option a fit takes. The command line's
arguments (``shapespace fit`` and ``batch``), :func:`shapespace.batch.fit_many`,
the Blender add-on's properties and the MeshLab filter's parameters are
generated from the :class:`Option` records here; :meth:`FitOptions.validate`
is the one check of their values.

Nothing here imports numpy: the command line builds its parser from this
module without loading the numerical stack.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from .errors import ShapespaceError

__all__ = ["Option", "FitOptions", "HeadOptions", "option", "add_arguments", "DEFAULT_TAU_MM", "PAPER_TAU_MM"]

#: the paper's truncation distance of Eq. 12 (mm): the default of ``tau``, and the length for
#: which the detail stage's own lengths are given (they scale with ``tau / PAPER_TAU_MM``)
PAPER_TAU_MM = 10.0
DEFAULT_TAU_MM = PAPER_TAU_MM


@dataclass(frozen=True)
class Option:
    """One fit option: what the front ends show and what :meth:`FitOptions.validate` checks.

    Attributes
    ----------
    name : str
        The keyword of :func:`shapespace.fit` (``--name-with-dashes`` on the command line).
    default : object
        The default value (None: decided by the fit, see ``help``).
    kind : type
        ``bool``, ``int``, ``float``, ``str``, ``tuple`` (of str), or ``object``
        (checked by ``convert``).
    help : str
        One sentence for help texts and tooltips (no default: the front ends add it).
    label : str
        Short name for a panel or dialog.
    unit : str
        Unit of the value ("mm", "sigma", ...), or "".
    choices : tuple of str, optional
        The values allowed (for ``str`` options).
    low, above : float, optional
        Inclusive (``low``) or exclusive (``above``) lower bound.
    soft_max : float, optional
        Upper end of a host's slider (not a limit).
    models : tuple of str, optional
        Model kinds the option applies to (a non-default value for another
        kind is an error); None: every kind.
    optional : bool
        None is allowed (the fit decides, see ``help``).
    cli : bool
        Whether the command line offers it.
    host_default : dict, optional
        Front end -> default there, where a host deliberately differs (said in
        its ``help``).
    convert : callable(value, shown) -> value, optional
        The conversion and check of an option that is not one plain kind.
    """

    name: str
    default: object
    kind: type
    help: str
    label: str = ""
    unit: str = ""
    choices: tuple | None = None
    low: float | None = None
    above: float | None = None
    soft_max: float | None = None
    models: tuple | None = None
    optional: bool = False
    cli: bool = True
    host_default: dict | None = None
    convert: object = None

    @property
    def flag(self) -> str:
        """The command line's flag: ``--gauss-newton``."""
        return "--" + self.name.replace("_", "-")

    def default_for(self, front_end: str) -> object:
        """The default in a front end (``"cli"``, ``"blender"``, ``"meshlab"``)."""
        return (self.host_default or {}).get(front_end, self.default)

    def argv(self, value) -> list:
        """The command-line words that give ``value`` (none for None or an empty text)."""
        if value is None or (isinstance(value, str) and not value):
            return []
        if self.kind is bool:
            return [self.flag if value else "--no-" + self.flag[2:]]
        if self.kind is tuple and not isinstance(value, str):
            value = ",".join(str(v) for v in value)
        elif self.kind is float:
            value = repr(float(value))
        elif self.kind is int:
            value = str(int(value))
        return [self.flag, str(value)]

    def check(self, value, shown: str | None = None):
        """``value`` converted to the option's kind; a ShapespaceError naming ``shown`` when it is not allowed."""
        shown = shown or self.name
        if self.convert is not None:
            return self.convert(value, shown)
        if value is None:
            if self.optional:
                return None
            raise ShapespaceError(f"{shown} must be given (got None)")
        value = self._convert(value, shown)
        if self.choices is not None and value not in self.choices:
            quoted = [repr(c) for c in self.choices]
            allowed = quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]
            raise ShapespaceError(f"{shown} must be {allowed}, got {value!r}")
        unit = f" {self.unit}" if self.unit and self.unit != "sigma" else ""
        if self.above is not None and not value > self.above:
            raise ShapespaceError(f"{shown} must be > {_num(self.above)}{unit}, got {value}")
        if self.low is not None and not value >= self.low:
            raise ShapespaceError(f"{shown} must be >= {_num(self.low)}{unit}, got {value}")
        return value

    def _convert(self, value, shown):
        if self.kind is tuple:
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            try:
                return tuple(str(v) for v in value)
            except TypeError:
                raise ShapespaceError(f"{shown} must be a list of names, got {value!r}") from None
        if self.kind is bool:
            if isinstance(value, bool) or type(value).__name__ == "bool_":
                return bool(value)
            raise ShapespaceError(f"{shown} must be True or False, got {value!r}")
        if self.kind is str:
            if not isinstance(value, str):
                raise ShapespaceError(f"{shown} must be a string, got {value!r}")
            return value
        try:
            if self.kind is int:
                if isinstance(value, bool) or float(value) != int(value):
                    raise ValueError
                return int(value)
            out = float(value)
        except (TypeError, ValueError, OverflowError):
            raise ShapespaceError(f"{shown} must be a{'n integer' if self.kind is int else ' number'}, "
                                  f"got {value!r}") from None
        if out != out or out in (float("inf"), float("-inf")):
            raise ShapespaceError(f"{shown} must be a finite number, got {value!r}")
        return out


def _num(x) -> str:
    return str(int(x)) if float(x) == int(x) else str(x)


def option(default, kind, help, **kw):
    """A dataclass field carrying its :class:`Option` (the field's name fills ``Option.name``)."""
    return field(default=default, metadata={"option": (default, kind, help, kw)})


def _spacing_or_bool(value, shown):
    """``reduce``: True, False, or a spacing in mm (> 0)."""
    if value is None or isinstance(value, bool) or type(value).__name__ == "bool_":
        return bool(value)
    try:
        spacing = float(value)
    except (TypeError, ValueError):
        raise ShapespaceError(f"{shown} must be True, False or a spacing in mm, got {value!r}") from None
    if not spacing > 0 or spacing == float("inf"):
        raise ShapespaceError(f"{shown}: the spacing must be > 0 mm, got {value}")
    return spacing



def _units(value, shown):
    """``units``: ``"mm"``, ``"cm"`` or ``"m"``, or None (inferred from the scan's size)."""
    if value is None or value in ("mm", "cm", "m"):
        return value
    raise ShapespaceError(f"{shown}: unknown units {value!r} (use 'mm', 'cm' or 'm')")


def _bool_or_source(value, shown):
    """``texture``: True or False, or a colour source a host hands over (passed on as it is)."""
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return bool(value)
    if isinstance(value, (int, float, str)):
        raise ShapespaceError(f"{shown} must be True or False (or a ColourSource), got {value!r}")
    return value


class _Options:
    """What :class:`FitOptions` and :class:`HeadOptions` share: the option records, checks, conversions."""

    @classmethod
    def options(cls) -> tuple:
        """The :class:`Option` of every field, in declaration order."""
        out = []
        for f in fields(cls):
            default, kind, help, kw = f.metadata["option"]
            out.append(Option(f.name, default, kind, help, **kw))
        return tuple(out)

    @classmethod
    def names(cls) -> tuple:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def get(cls, name: str) -> Option:
        """The :class:`Option` called ``name``."""
        for opt in cls.options():
            if opt.name == name:
                return opt
        raise KeyError(name)

    @classmethod
    def from_args(cls, args, **given):
        """The options of an argparse namespace (its attributes named after the options), then ``given``.

        Only options offered on the command line (``Option.cli``) are read
        (``--head`` is the fit's output file, not the ``head`` option); an
        option the namespace lacks keeps its default; an empty
        ``--model-landmarks`` is not given (None).
        """
        values = {}
        for opt in cls.options():
            if opt.cli and hasattr(args, opt.name):
                value = getattr(args, opt.name)
                values[opt.name] = None if opt.kind is tuple and value == "" else value
        values.update(given)
        return cls(**values)

    @classmethod
    def from_kwargs(cls, kwargs: dict, what: str = "fit()"):
        """The options from keyword arguments; an unknown keyword is a TypeError naming it."""
        unknown = sorted(set(kwargs) - set(cls.names()))
        if unknown:
            raise TypeError(f"{what} got unexpected options {', '.join(unknown)} "
                            f"({cls.__name__}: {', '.join(cls.names())})")
        return cls(**kwargs)

    def replace(self, **changes):
        """A copy with ``changes``."""
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.names()}

    def validate(self, model=None, shown=None):
        """The options with each value checked and converted (a new object); ``model`` adds its kind's checks.

        Parameters
        ----------
        model : shape model, optional
            Options of one model kind (``max_level`` of a wavelet model) are
            checked against it: its kind and its levels.
        shown : callable(Option) -> str, optional
            How an error names the option (default: its keyword; the command
            line gives ``Option.flag``).

        Raises
        ------
        ShapespaceError
            One line naming the option and the value.
        """
        shown = shown or (lambda opt: opt.name)
        values = {}
        for opt in self.options():
            value = opt.check(getattr(self, opt.name), shown(opt))
            if model is not None and value is not None and value != opt.default and opt.models is not None \
                    and getattr(model, "kind", None) not in opt.models:
                raise ShapespaceError(f"{shown(opt)} applies to {' and '.join(opt.models)} models only "
                                      f"(this model is {getattr(model, 'kind', '?')})")
            values[opt.name] = value
        out = type(self)(**values)
        out._check_model(model, shown)
        return out

    def _check_model(self, model, shown) -> None:
        """Checks that need the model (none here)."""


def add_arguments(parser, options, prefix: str = "") -> None:
    """Add an argparse argument per :class:`Option` offered on the command line (``Option.cli``).

    Parameters
    ----------
    parser : argparse.ArgumentParser or argument group
    options : iterable of Option
        E.g. ``FitOptions.options()``; the dest of each is the option's name.
    prefix : str
        Put before each help text (``"head: "``).

    Notes
    -----
    A bool defaulting to False is a switch (``--refine``), one defaulting to
    True has its ``--no-`` form (``--no-detail``); a list of names
    (``model_landmarks``) is one comma-separated text, split by
    :meth:`Option.check`. Help texts end with the default and its unit.
    """
    import argparse
    types = {int: int, float: float}
    for opt in options:
        if not opt.cli:
            continue
        text = (prefix + opt.help).replace("%", "%%")
        if opt.kind is not bool and opt.default_for("cli") is not None:
            text += f" (default: %(default)s{' ' + opt.unit if opt.unit else ''})"
        if opt.kind is bool:
            action = argparse.BooleanOptionalAction if opt.default_for("cli") else "store_true"
            parser.add_argument(opt.flag, action=action, default=bool(opt.default_for("cli")), help=text)
            continue
        extra = {"choices": opt.choices} if opt.choices else {}
        parser.add_argument(opt.flag, type=types.get(opt.kind, str), default=opt.default_for("cli"),
                            help=text, **extra)


@dataclass(frozen=True)
class FitOptions(_Options):
    """How a fit is made (paper Sec. 4): alignment, energy, prior and optimiser settings.

    Every field is an :class:`Option` (see :meth:`options`); lengths are in
    scan millimetres whatever the scan's units.
    """

    align: str | None = option(
        None, str, "initial alignment: from landmarks, automatic (spin images + RANSAC + ICP), or none "
        "(the scan is already in model coordinates); default: landmarks when landmarks are given, else auto",
        label="Alignment", choices=("landmarks", "auto", "none"), optional=True)
    model_landmarks: tuple | None = option(
        None, tuple, "model landmark names matching the scan landmarks, in order, e.g. "
        "right_eye_inner,left_eye_inner,nose_tip,mouth_right,mouth_left (default: the names in the "
        "landmark file, or the default eight)", label="Model landmarks", optional=True)
    units: str | None = option(
        None, str, "scan units (default: inferred from the scan's size, and reported)",
        label="Scan units", choices=("mm", "cm", "m"), optional=True, convert=_units)
    tau: float = option(
        DEFAULT_TAU_MM, float, "truncation distance of the energy (Eq. 12), in scan millimetres",
        label="Tau (mm)", unit="mm", above=0.0, soft_max=100.0)
    box: float = option(
        1.0, float, "hyper-box prior (Eq. 14): each parameter within box x its standard deviation",
        label="Box", unit="sigma", above=0.0, soft_max=5.0)
    max_level: int | None = option(
        None, int, "wavelet: finest level fitted (default: all)", label="Max level", low=0,
        soft_max=8, models=("wavelet",), optional=True)
    samples: int = option(
        50, int, "wavelet: values sampled per coefficient component", label="Samples", low=2,
        soft_max=200)
    gaussian: float = option(
        0.0, float, "PCA: weight of a Gaussian prior on the parameters, 0 = off", label="Gaussian prior",
        low=0.0, soft_max=10.0, models=("pca",))
    refine: bool = option(
        False, bool, "refine a landmark alignment by robust ICP of the mean onto the scan",
        label="Refine alignment")
    gauss_newton: int = option(
        30, int, "Gauss-Newton iterations of the global fit (PCA, and the wavelet model's global start), "
        "0 = off (PCA: L-BFGS-B alone, the paper's fit)", label="Gauss-Newton iterations", low=0,
        soft_max=100)
    max_evals: int | None = option(
        None, int, "PCA: L-BFGS-B energy evaluations (default: 1000 with gauss_newton 0, the authors' "
        "budget; none after the Gauss-Newton stage; 5 with a gaussian prior)", label="Energy evaluations",
        low=0, optional=True, models=("pca",))
    detail: bool = option(
        True, bool, "the detail stage after the model fit: a small, smooth displacement along the normal "
        "where the scan is close and normal-compatible (off: the paper's plain model fit)",
        label="Detail stage")
    start: str = option(
        "global", str, "wavelet: start from a fit of the model's global part and stay near it where the "
        "scan says nothing, or from the mean (the paper's fit)", label="Start",
        choices=("global", "mean"))
    expression: str | None = option(
        None, str, "fit the scan's facial expression (the model's ICT expression shapes, weights 0..1) "
        "together with the identity (models with ICT expressions; experimental), or none (the scan is "
        "taken as neutral, the default)", label="Expression", choices=("fit", "none"), optional=True)
    seed: int = option(0, int, "seed of the surface sampling and RANSAC", label="Seed")
    n_scan_samples: int = option(
        80000, int, "a mesh scan that is not reduced is represented by this many surface samples plus its "
        "vertices", label="Surface samples", low=1, cli=False)
    reduce: object = option(
        True, object, "reduce a scan denser than the fit can use to one point per voxel (True: the "
        "spacing follows from the model and tau; a number: this spacing in mm; False: every point)",
        label="Reduce dense scans", cli=False, convert=_spacing_or_bool)

    def _check_model(self, model, shown) -> None:
        if model is not None and self.expression == "fit" and \
                not len(getattr(getattr(model, "head_", None), "expression_names", ()) or ()):
            raise ShapespaceError(f"{shown(self.get('expression'))} fit needs a model with expression shapes "
                                  "(trained from an ICT-FaceKit head source); this model has none")
        if model is None or self.max_level is None:
            return
        levels = getattr(model, "levels_of_coef_", None)
        if levels is None:
            return
        top = int(max(int(v) for v in levels)) if len(levels) else 0
        if not 0 <= self.max_level <= top:
            raise ShapespaceError(f"{shown(self.get('max_level'))} must be within 0..{top} for this model, "
                                  f"got {self.max_level}")

    def resolved_align(self, has_landmarks: bool) -> str:
        """``align`` with its default: landmarks when scan landmarks are given, else auto."""
        return self.align or ("landmarks" if has_landmarks else "auto")


@dataclass(frozen=True)
class HeadOptions(_Options):
    """The whole-head outputs of a fit (models with an ICT-FaceKit head asset)."""

    head: bool = option(
        False, bool, "complete the fit to the model's whole head: UVs, materials, parts and the "
        "expressions (models trained from an ICT-FaceKit head source; Blender: skipped for other models)",
        label="Whole head", cli=False, host_default={"blender": True})
    arkit: bool = option(
        False, bool, "the head's expressions under ARKit's blendshape names (browInnerUp and cheekPuff "
        "merged, ICT's extras left out: 51 of ARKit's 52, ICT has no tongueOut)", label="ARKit names")
    head_components: int = option(
        0, int, "PCA: also the head's change along this many leading components", label="Head components",
        low=0, cli=False)
    texture: bool = option(
        True, bool, "bake the scan's colours (vertex colours or texture) onto the head's UVs",
        label="Bake texture", convert=_bool_or_source)
    texture_size: int = option(
        2048, int, "width and height of each baked texture, texels", label="Texture size", unit="px",
        low=1, soft_max=8192)
    glb_units: str = option(
        "m", str, "unit of a GLB head's positions: metres (glTF's unit, what other tools expect) or "
        "millimetres", label="GLB units", choices=("m", "mm"))
    head_expression: str = option(
        "neutral", str, "an OBJ or PLY head (no shape keys) written neutral or with the scan's fitted "
        "expression applied (a GLB is always neutral, its morph weights the fitted ones; MeshLab's head "
        "layer: fitted by default)", label="Head expression", choices=("neutral", "fitted"),
        host_default={"meshlab": "fitted"})

    def _check_model(self, model, shown) -> None:
        if model is not None and self.head:
            model.require_head()              # a clear error for a model without a head asset

