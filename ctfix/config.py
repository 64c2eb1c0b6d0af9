"""Typed stage configurations: every knob defined once.

A stage's configuration is a frozen dataclass deriving from :class:`Config` whose fields
are declared with :func:`option`. The field name is the key in a pipeline file
(snake_case) and, in kebab-case, the command-line option; the field's metadata carry the
help text, the unit (in the name), the range and the choices. Values are checked when the
object is made, so a bad value is refused before any work runs, with one message that
names the key (and the file, when there is one).
"""

from __future__ import annotations

import math
import os
import typing
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from types import UnionType

from ctfix.errors import InputError

SCALARS = (bool, int, float, str)


@dataclass(frozen=True)
class Spec:
    """What a field accepts (bounds named as pydantic names them).

    Attributes
    ----------
    doc : str
        One line for ``--help`` and ``--print-config``.
    ge, gt, le : float, optional
        Lower bound (inclusive ``ge`` or exclusive ``gt``) and inclusive upper bound.
    choices : tuple of str, optional
        The only values allowed.
    aliases : tuple of str
        Extra command-line spellings (e.g. ``--rate`` for ``rate_hz``).
    cli : bool
        Whether the field is a command-line option at all.
    path : bool
        A file name: in a pipeline file it is relative to that file's folder.
    """

    doc: str
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    choices: tuple[str, ...] | None = None
    aliases: tuple[str, ...] = ()
    cli: bool = True
    path: bool = False


def option(
    default,
    doc: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    choices=None,
    aliases: tuple[str, ...] = (),
    cli: bool = True,
    path: bool = False,
):
    """A config field with its help, range and choices (see :class:`Spec`)."""
    spec = Spec(doc, ge, gt, le, None if choices is None else tuple(choices), tuple(aliases), cli, path)
    return field(default=default, metadata={"ctfix": spec})


def spec_of(f) -> Spec:
    """The :class:`Spec` of a dataclass field (a bare field gets an empty one)."""
    return f.metadata.get("ctfix") or Spec("")


def field_type(cls: type, name: str) -> tuple[type, bool]:
    """``(scalar type, optional)`` of a config field, from its annotation."""
    hint = typing.get_type_hints(cls)[name]
    args = typing.get_args(hint)
    if (typing.get_origin(hint) in (typing.Union, UnionType)) and type(None) in args:
        (base,) = [a for a in args if a is not type(None)]
        return base, True
    return hint, False


def check_value(cls: type, name: str, value, where: str = "", key: str | None = None):
    """Coerce and check one value for field ``name`` of ``cls``.

    Parameters
    ----------
    where : str
        Prefix for messages, e.g. ``"segment."`` for a pipeline key.
    key : str, optional
        The name messages use instead (e.g. ``"--max-error-mm"``).

    Returns
    -------
    The value, as the field's type (an int given for a float becomes a float).

    Raises
    ------
    ValueError
        Wrong type, non-finite number, out of range, not one of the choices; the message
        names ``where + name``.
    """
    base, optional = field_type(cls, name)
    spec = spec_of(next(f for f in fields(cls) if f.name == name))
    key = key or where + name
    if value is None:
        if optional:
            return None
        raise ValueError(f"{key} must be {getattr(base, '__name__', base)}, not absent")
    if typing.get_origin(base) is list:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{key} must be a list of strings{' or absent' if optional else ''}, not {value!r}")
        return list(value)
    ok = {
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        bool: isinstance(value, bool),
        str: isinstance(value, str),
    }.get(base, True)
    if not ok:
        raise ValueError(f"{key} must be {base.__name__}{' or absent' if optional else ''}, not {value!r}")
    if base is float:
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{key} must be a finite number, not {value}")
    if spec.choices is not None and value not in spec.choices:
        raise ValueError(f"{key} must be one of {', '.join(spec.choices)}, not {value!r}")
    below = (spec.ge is not None and value < spec.ge) or (spec.gt is not None and value <= spec.gt)
    if below or (spec.le is not None and value > spec.le):
        lo = f"{spec.ge}" if spec.ge is not None else (f"{spec.gt} (exclusive)" if spec.gt is not None else "-inf")
        raise ValueError(f"{key} = {value} is outside {lo}..{spec.le if spec.le is not None else 'inf'}")
    return value


@dataclass(frozen=True)
class Config:
    """Base of every stage configuration: fields are checked at construction.

    Raises
    ------
    ValueError
        A field's value is of the wrong type, non-finite, out of range or not one of its
        choices (the message names the field).
    """

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (*SCALARS, list)) or value is None:
                object.__setattr__(self, f.name, check_value(type(self), f.name, value))


def from_table(cls: type, table, source: str | os.PathLike | None = None, section: str = ""):
    """Make a ``cls`` from a TOML table; unknown keys and bad values are refused.

    Raises
    ------
    InputError
        Naming ``section.key`` and ``source``.
    """
    where = f"{section}." if section else ""
    if not isinstance(table, dict):
        raise InputError(source, f"[{section}] must be a table")
    known = [f.name for f in fields(cls)]
    values = {}
    for key, value in table.items():
        if key not in known:
            raise InputError(source, f"unknown key {where}{key} (known: {', '.join(known)})")
        try:
            values[key] = check_value(cls, key, value, where)
        except ValueError as exc:
            raise InputError(source, str(exc)) from None
        if spec_of(next(f for f in fields(cls) if f.name == key)).path and values[key] and source is not None:
            values[key] = str(Path(source).parent / values[key])
    try:
        return cls(**values)
    except ValueError as exc:  # a check across fields
        raise InputError(source, f"{where}{exc}" if section else str(exc)) from None


def with_values(config, values: dict, source: str | os.PathLike | None = None, section: str = ""):
    """``config`` with some fields replaced, checked as :func:`from_table` checks them."""
    merged = {f.name: getattr(config, f.name) for f in fields(config)}
    merged.update(values)
    return from_table(type(config), merged, source, section)


def defaults(cls: type) -> dict:
    """Field name to default value."""
    return {f.name: (f.default if f.default is not MISSING else f.default_factory()) for f in fields(cls)}


def toml_value(value) -> str:
    """A scalar as TOML writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return str(value)


def to_toml(config, section: str) -> str:
    """One ``[section]`` table with every field, its help as a comment; absent values
    (None) are written as comments, since TOML has no null."""
    lines = [f"[{section}]"]
    for f in fields(config):
        value, spec = getattr(config, f.name), spec_of(f)
        note = f"  # {spec.doc}" if spec.doc else ""
        lines.append(f"# {f.name} = (unset){note}" if value is None else f"{f.name} = {toml_value(value)}{note}")
    return "\n".join(lines)


__all__ = [
    "Config",
    "Spec",
    "check_value",
    "defaults",
    "field_type",
    "from_table",
    "option",
    "replace",
    "spec_of",
    "to_toml",
    "toml_value",
    "with_values",
]
