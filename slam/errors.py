"""Errors of the ``slam`` room."""

from __future__ import annotations

import math
import numbers

from datasets.errors import Trust3RError
from uncertainty.errors import UnknownNameError


class SlamError(Trust3RError):
    """Tracking, backend or evaluation failure the user can act on."""


class EvaluationError(SlamError):
    """Trajectories cannot be evaluated (no overlap in time, too few poses, ...)."""


class ConfigError(SlamError):
    """A configuration value or file is invalid.

    Raised where a config dataclass is built (``__post_init__``); the one-line message names
    ``Class.field``, the value and the rule, e.g.
    ``FrontendConfig.tangent_sigma: nan (must be a finite number >= 0)``.
    ``slam.config`` re-exports it.
    """


class ConfigNameError(ConfigError, UnknownNameError):
    """A string option outside its valid set; the message lists the valid values.

    Also an ``uncertainty.errors.UnknownNameError`` (and so a ``ValueError``), like the
    unknown-name errors of the consumers.
    """

    def __init__(self, where: str, name, valid, shown: str | None = None):
        self.kind, self.name, self.valid = where, name, list(valid)
        shown = repr(tuple(valid)) if shown is None else shown
        msg = f"{where}: unknown {name!r}; valid: {shown}"
        Exception.__init__(self, msg)
        self.args = (msg,)


# ---------------------------------------------------------------- config field checks
# Used by the config dataclasses' ``__post_init__`` (slam.frontend, slam.backend,
# slam.pipeline); ``obj`` is the dataclass instance, ``name`` the field.


def _where(obj, name: str) -> str:
    return f"{type(obj).__name__}.{name}"


def _show(value) -> str:
    if isinstance(value, bool):
        return repr(value)
    if isinstance(value, numbers.Integral):
        return repr(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    return repr(value)


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _range_text(gt, ge, le) -> str:
    low = f"({gt}" if gt is not None else (f"[{ge}" if ge is not None else None)
    if le is not None and low is not None:
        return f" in {low}, {le}]"
    if gt is not None:
        return f" > {gt}"
    if ge is not None:
        return f" >= {ge}"
    if le is not None:
        return f" <= {le}"
    return ""


def check_real(obj, name: str, *, gt=None, ge=None, le=None) -> None:
    """``obj.name`` is a finite real number (not a bool) with ``> gt``, ``>= ge``, ``<= le``."""
    value = getattr(obj, name)
    ok = _is_real(value) and math.isfinite(value)
    if ok:
        ok = ((gt is None or value > gt) and (ge is None or value >= ge)
              and (le is None or value <= le))
    if not ok:
        rule = "a finite number" + _range_text(gt, ge, le)
        raise ConfigError(f"{_where(obj, name)}: {_show(value)} (must be {rule})")


def check_int(obj, name: str, *, ge: int) -> None:
    """``obj.name`` is an integer (not a bool) ``>= ge``."""
    value = getattr(obj, name)
    if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= ge):
        raise ConfigError(f"{_where(obj, name)}: {_show(value)} (must be an integer >= {ge})")


def check_bool(obj, name: str) -> None:
    """``obj.name`` is True or False."""
    value = getattr(obj, name)
    if not isinstance(value, bool) and type(value).__name__ != "bool_":  # numpy.bool_
        raise ConfigError(f"{_where(obj, name)}: {_show(value)} (must be true or false)")


def check_choice(obj, name: str, valid, shown: str | None = None) -> None:
    """``obj.name`` is one of ``valid`` (raises ``ConfigNameError`` listing them)."""
    value = getattr(obj, name)
    try:
        ok = value in valid
    except TypeError:  # unhashable value against a mapping
        ok = False
    if not ok or (value is not None and not isinstance(value, str)):
        raise ConfigNameError(_where(obj, name), value, valid, shown)


def check_type(obj, name: str, cls: type) -> None:
    """``obj.name`` is an instance of ``cls``."""
    value = getattr(obj, name)
    if not isinstance(value, cls):
        raise ConfigError(f"{_where(obj, name)}: {type(value).__name__} value {value!r} "
                          f"(must be a {cls.__name__})")


def check_enum(obj, name: str, enum_cls: type, *, optional: bool = False) -> None:
    """``obj.name`` is a member of the ``str``-valued Enum ``enum_cls`` or one of its values
    (or None with ``optional``); a value is replaced by its member.

    The replacement uses ``object.__setattr__``, so it works in a frozen dataclass's
    ``__post_init__``; ``config.robust == "huber"`` keeps working for a ``StrEnum``. Anything
    else raises ``ConfigNameError`` listing the valid values, e.g.
    ``FrontendConfig.robust: unknown 'tukey'; valid: ('huber', 'cauchy', 'none')``.
    """
    value = getattr(obj, name)
    if isinstance(value, enum_cls) or (value is None and optional):
        return
    member = None
    if isinstance(value, str):
        try:
            member = enum_cls(value)
        except ValueError:
            pass
    if member is None:
        values = [m.value for m in enum_cls]
        # Without None the list reads as check_choice's: valid: ('dense', 'between').
        shown = ", ".join(repr(v) for v in values) + " or None" if optional else None
        raise ConfigNameError(_where(obj, name), value, values + [None] * optional, shown)
    object.__setattr__(obj, name, member)
