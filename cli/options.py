"""Command-line options derived from the stages' typed configurations.

Every field of a :class:`ctfix.config.Config` becomes a ``--kebab-case`` option with the
field's default and help, so a command's options, a pipeline file's keys and ``--set``
share one definition. Values are checked by the config, not by the option parser, so a
bad value is one ``ctfix: error:`` line naming the option.

A config lives in its stage's module, which imports that stage's libraries (numba,
trimesh, Open3D: seconds). :func:`deferred_command` registers a command by the config's
dotted name; :class:`DeferredCommands` builds it, importing the stage, only when that
command runs or shows its ``--help``, so ``ctfix --help`` and the other commands start
without them.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import typing
from dataclasses import fields
from typing import Callable, Optional

import click
import typer
from typer.core import TyperCommand, TyperGroup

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
        # The command may name its config classes only for type checkers (not imported).
        hints = typing.get_type_hints(func, localns={cls.__name__: cls for cls in configs.values()})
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


def _config_class(dotted: str) -> type:
    """``"ctfix.ct.chain:SegmentConfig"`` -> the class (its module imported now)."""
    module, _, name = dotted.partition(":")
    return getattr(importlib.import_module(module), name)


class DeferredCommands(TyperGroup):
    """The ``ctfix`` command group: commands registered with :func:`deferred_command`
    are listed from their docstrings and built when they are invoked.

    Attributes
    ----------
    deferred : dict
        Command name to ``(function, {argument: "module:ConfigClass"}, position among
        the app's other commands)``.
    """

    deferred: dict[str, tuple[Callable, dict[str, str], int]] = {}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        eager = list(self.commands.items())
        ordered: list[tuple[str, click.Command]] = []
        for position in range(len(eager) + len(self.deferred) + 1):
            ordered += [
                (name, TyperCommand(name, help=inspect.getdoc(func)))
                for name, (func, _, at) in self.deferred.items()
                if at == position
            ]
            if position < len(eager):
                ordered.append(eager[position])
        self.commands = dict(ordered)
        self._built: set[str] = set()

    def load(self, name: str) -> click.Command | None:
        """Command ``name`` with its options (a deferred one is built now, its stage imported)."""
        if name in self.deferred and name not in self._built:
            func, configs, _ = self.deferred[name]
            one = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
            one.command(name)(with_config(**{arg: _config_class(dotted) for arg, dotted in configs.items()})(func))
            self.commands[name] = typer.main.get_command(one)
            self._built.add(name)
        return self.commands.get(name)

    def resolve_command(self, ctx: click.Context, args: list[str]):
        if args:
            self.load(args[0])
        return super().resolve_command(ctx, args)


def deferred_command(app: typer.Typer, name: str | None = None, **configs: str):
    """Register a command of ``app`` (a typer app with ``cls=DeferredCommands``) whose
    options come from configs named ``"module:Class"``, as :func:`with_config` takes the
    classes; it keeps its place among the app's commands in ``--help``."""

    def decorate(func):
        command = name or func.__name__.replace("_", "-")
        DeferredCommands.deferred[command] = (func, dict(configs), len(app.registered_commands))
        return func

    return decorate
