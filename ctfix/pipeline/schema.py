"""Pipeline files: typed, validated TOML.

A pipeline file names the stages that run and has one table per stage; each table is
checked against that stage's typed configuration (:mod:`ctfix.config`), so an unknown key,
a wrong type or an out-of-range value is an error that names the key and the file.

A ``[robot]`` table (:mod:`ctfix.runtime.robot.table`) names the robot of every stage that
drives one (``evaluate``); a stage table's own robot keys override it, and it overrides a
fixture set's ``[robot]``.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ctfix.config import Config, from_table, to_toml, toml_value, with_values
from ctfix.errors import InputError
from ctfix.pipeline.stages import DEFAULT_STAGES, EXTERNAL, STAGES, producer
from ctfix.runtime.robot.table import ROBOT_KEYS, read_robot_table, resolve_robot


@dataclass(frozen=True)
class Pipeline:
    """A whole pipeline: its name, the stages that run (in order) and every stage's
    configuration (``pipeline.segment`` is the segment stage's)."""

    name: str = "default"
    stages: tuple[str, ...] = DEFAULT_STAGES
    configs: dict[str, Config] = field(default_factory=lambda: {n: s.config() for n, s in STAGES.items()})

    def __getattr__(self, name: str):
        configs = self.__dict__.get("configs", {})
        if name in configs:
            return configs[name]
        raise AttributeError(name)

    def to_toml(self) -> str:
        """Every stage's resolved configuration, as a pipeline file."""
        head = f"name = {toml_value(self.name)}\nstages = {toml_value(list(self.stages))}\n"
        return head + "".join(f"\n{to_toml(self.configs[n], n)}\n" for n in STAGES)


def parse_pipeline(data: dict, path=None) -> Pipeline:
    """Validate a pipeline mapping (as read from TOML).

    Raises
    ------
    InputError
        Unknown keys, wrong types or out-of-range values, an empty or misordered stage
        list, a stage whose inputs no earlier stage makes; naming the key and the file.
    """
    known = {"name", "stages", "robot", *STAGES}
    for key in data:
        if key not in known:
            raise InputError(path, f"unknown key {key} (known: {', '.join(sorted(known))})")
    stages = data.get("stages", list(DEFAULT_STAGES))
    if not isinstance(stages, list) or any(s not in STAGES for s in stages):
        raise InputError(path, f"stages must be a list drawn from {', '.join(STAGES)}, not {stages!r}")
    if not stages:
        raise InputError(path, "stages is empty: nothing would run")
    if stages != [s for s in STAGES if s in stages]:
        raise InputError(path, f"stages must keep the order {', '.join(STAGES)}")
    made = set(EXTERNAL)
    for name in stages:
        for artefact in STAGES[name].inputs:
            if artefact not in made:
                raise InputError(path, f"stage {name} needs stage {producer(artefact).name}")
        made.update(STAGES[name].outputs, STAGES[name].extras)
    name = data.get("name", Path(path).stem if path else "pipeline")
    if not isinstance(name, str):
        raise InputError(path, f"name must be str, not {name!r}")
    configs = {s: from_table(STAGES[s].config, data.get(s, {}), path, s) for s in STAGES}
    if "robot" in data:
        robot = read_robot_table(data["robot"], path)
        named = [k for k in ROBOT_KEYS if k in data["robot"]]
        for s, config in configs.items():
            if all(hasattr(config, k) for k in ROBOT_KEYS):
                # Only the keys the pipeline names: a default (no tool offset) written here
                # would read later as given and replace the fixture set's own.
                resolved = asdict(resolve_robot(config, robot))
                configs[s] = with_values(config, {k: resolved[k] for k in named}, path, s)
    return Pipeline(name=name, stages=tuple(stages), configs=configs)


def load_pipeline(path: str | os.PathLike, overrides: list[str] = ()) -> Pipeline:
    """Read and validate a pipeline file, then apply ``stage.key=value`` overrides.

    Override values are parsed as TOML values (``segment.max_error_mm=0.5``,
    ``evaluate.scenario="slide"``; a bare word is taken as a string).

    Raises
    ------
    InputError
        A missing or invalid file, or a bad override, naming the key and the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such pipeline file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid TOML ({exc})") from None
    for item in overrides:
        key, sep, raw = item.partition("=")
        stage, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise InputError(path, f"--set {item!r}: expected stage.key=value")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        data.setdefault(stage, {})
        if not isinstance(data[stage], dict):
            raise InputError(path, f"--set {item!r}: {stage} is not a stage table")
        data[stage][name] = value
    return parse_pipeline(data, path)


__all__ = ["Pipeline", "load_pipeline", "parse_pipeline"]
