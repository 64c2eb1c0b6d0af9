"""Command-line options derived from the stages' typed configurations.

Every field of a :class:`ctfix.config.Config` becomes a ``--kebab-case`` option with the
field's default and help, so a command's options, a pipeline file's keys and ``--set``
share one definition. Values are checked by the config, not by the option parser, so a
bad value is one ``ctfix: error:`` line naming the option.
"""

from __future__ import annotations

import functools
import inspect
import typing
from dataclasses import fields
from typing import Optional

import typer

from ctfix.config import check_value, field_type, spec_of
from ctfix_cli.report import fail


def option_name(field_name: str) -> str:
    """``max_error_mm`` -> ``--max-error-mm``."""
    return "--" + field_name.replace("_", "-")


def _help(spec) -> str:
    bounds = []
    if spec.ge is not None:
        bounds.append(f">= {spec.ge:g}")
    if spec.gt is not None:
        bounds.append(f"> {spec.gt:g}")
    if spec.le is not None:
        bounds.append(f"<= {spec.le:g}")
    return spec.doc + (f" [{', '.join(bounds)}]" if bounds else "")


def cli_fields(cls: type) -> list:
    """The fields of ``cls`` that are command-line options."""
    return [f for f in fields(cls) if spec_of(f).cli]


def make_config(cls: type, values: dict):
    """Build ``cls`` from parsed option values; a bad one ends the command with one line."""
    try:
        checked = {name: check_value(cls, name, v, key=option_name(name)) for name, v in values.items()}
        return cls(**checked)
    except ValueError as exc:
        fail(str(exc))


def with_config(**configs: type):
    """Decorate a typer command: each config's fields become options, and the command
    receives the built configs as the keyword arguments named here.

    Example: ``@with_config(config=SegmentConfig)`` gives ``--preset``,
    ``--max-error-mm``, ... and calls the command with ``config=SegmentConfig(...)``.
    """

    def decorate(func):
        signature = inspect.signature(func)
        hints = typing.get_type_hints(func)
        own = [
            p.replace(annotation=hints.get(p.name, p.annotation))
            for p in signature.parameters.values()
            if p.name not in configs
        ]
        added = []
        for cls in configs.values():
            for f in cli_fields(cls):
                base, optional = field_type(cls, f.name)
                spec = spec_of(f)
                names = [option_name(f.name), *spec.aliases]
                if base is bool:  # both spellings, so a default of true can be turned off
                    names = [f"{n}/--no-{n[2:]}" for n in names]
                default = typer.Option(f.default, *names, help=_help(spec))
                annotation = Optional[base] if optional else base  # noqa: UP045 - typer reads Optional
                added.append(
                    inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation)
                )

        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            built = {
                arg: make_config(cls, {f.name: kwargs.pop(f.name) for f in cli_fields(cls)})
                for arg, cls in configs.items()
            }
            return func(*args, **kwargs, **built)

        params = own + added
        wrapper.__signature__ = signature.replace(parameters=params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper

    return decorate
