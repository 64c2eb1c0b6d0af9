"""Pipeline files: typed, validated TOML.

A pipeline file has one table per stage (``segment``, ``build``, ``register``,
``evaluate``); every key is checked against the stage's typed parameters, so an unknown
key, a wrong type or an out-of-range value is an error that names the key and the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import tomllib

from ctfix.errors import InputError


@dataclass(frozen=True)
class SegmentStage:
    preset: str = "bone"
    hu_min: float | None = None
    hu_max: float | None = None
    closing_mm: float = 0.0
    islands: str = "min_volume"
    min_island_mm3: float = 500.0
    smoothing: str = "taubin"
    smoothing_iterations: int = 10
    max_error_mm: float = 0.2
    target_faces: int | None = None
    series: str | None = None
    strict: bool = False


@dataclass(frozen=True)
class BuildStage:
    leaf_size: int = 4


@dataclass(frozen=True)
class RegisterStage:
    method: str = "auto"
    scan_points: int = 200
    scan_noise_mm: float = 0.25
    scan_outliers: float = 0.05
    scan_rotation_deg: float = 30.0
    scan_seed: int = 0


@dataclass(frozen=True)
class EvaluateStage:
    scenario: str = "random"
    duration_s: float = 3.0
    rate_hz: float = 1000.0
    tool_radius_mm: float = 0.0
    solver: str = "daqp"
    seed: int = 0


@dataclass(frozen=True)
class Pipeline:
    """A whole pipeline; ``stages`` lists the ones that run, in order."""

    name: str = "default"
    stages: tuple = ("segment", "build", "register", "evaluate")
    segment: SegmentStage = field(default_factory=SegmentStage)
    build: BuildStage = field(default_factory=BuildStage)
    register: RegisterStage = field(default_factory=RegisterStage)
    evaluate: EvaluateStage = field(default_factory=EvaluateStage)


STAGE_TYPES = {"segment": SegmentStage, "build": BuildStage, "register": RegisterStage, "evaluate": EvaluateStage}
CHOICES = {
    ("segment", "preset"): ("bone", "cortical"),
    ("segment", "islands"): ("largest", "min_volume"),
    ("segment", "smoothing"): ("taubin", "none"),
    ("register", "method"): ("auto", "icp", "kiss-icp"),
    ("evaluate", "scenario"): ("approach", "slide", "corner", "insertion", "plane", "random"),
    ("evaluate", "solver"): ("daqp", "osqp"),
}
# (stage, key) -> (lowest, highest) inclusive; None is open.
RANGES = {
    ("segment", "closing_mm"): (0.0, 20.0),
    ("segment", "min_island_mm3"): (0.0, None),
    ("segment", "smoothing_iterations"): (0, 1000),
    ("segment", "max_error_mm"): (0.0, None),
    ("segment", "target_faces"): (4, None),
    ("build", "leaf_size"): (1, 1024),
    ("register", "scan_points"): (3, 1_000_000),
    ("register", "scan_noise_mm"): (0.0, 10.0),
    ("register", "scan_outliers"): (0.0, 0.9),
    ("register", "scan_rotation_deg"): (0.0, 180.0),
    ("evaluate", "duration_s"): (0.001, 3600.0),
    ("evaluate", "rate_hz"): (1.0, 100_000.0),
    ("evaluate", "tool_radius_mm"): (0.0, 20.0),
}


def _coerce(path, key: str, value, annotation: str):
    optional = "None" in annotation
    if value is None and optional:
        return None
    base = annotation.replace(" | None", "")
    ok = {
        "float": isinstance(value, (int, float)) and not isinstance(value, bool),
        "int": isinstance(value, int) and not isinstance(value, bool),
        "bool": isinstance(value, bool),
        "str": isinstance(value, str),
    }.get(base)
    if not ok:
        raise InputError(path, f"{key} must be {base}{' or absent' if optional else ''}, not {value!r}")
    return float(value) if base == "float" else value


def _check(path, stage: str, key: str, value) -> None:
    if (stage, key) in CHOICES and value not in CHOICES[(stage, key)]:
        raise InputError(path, f"{stage}.{key} must be one of {', '.join(CHOICES[(stage, key)])}, not {value!r}")
    lo, hi = RANGES.get((stage, key), (None, None))
    if value is not None and ((lo is not None and value < lo) or (hi is not None and value > hi)):
        raise InputError(path, f"{stage}.{key} = {value} is outside {lo}..{hi if hi is not None else 'inf'}")


def _stage(path, stage: str, table) -> object:
    cls = STAGE_TYPES[stage]
    if not isinstance(table, dict):
        raise InputError(path, f"[{stage}] must be a table")
    known = {f.name: f for f in fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in known:
            raise InputError(path, f"unknown key {stage}.{key} (known: {', '.join(known)})")
        values[key] = _coerce(path, f"{stage}.{key}", value, str(known[key].type))
        _check(path, stage, key, values[key])
    return cls(**values)


def parse_pipeline(data: dict, path=None) -> Pipeline:
    """Validate a pipeline mapping (as read from TOML).

    Raises
    ------
    InputError
        Unknown keys, wrong types or out-of-range values, naming the key and the file.
    """
    known = {"name", "stages", *STAGE_TYPES}
    for key in data:
        if key not in known:
            raise InputError(path, f"unknown key {key} (known: {', '.join(sorted(known))})")
    stages = data.get("stages", list(Pipeline.stages))
    if not isinstance(stages, list) or any(s not in STAGE_TYPES for s in stages):
        raise InputError(path, f"stages must be a list drawn from {', '.join(STAGE_TYPES)}, not {stages!r}")
    order = [s for s in STAGE_TYPES if s in stages]
    if stages != order:
        raise InputError(path, f"stages must keep the order {', '.join(STAGE_TYPES)}")
    for needed, before in (("build", "segment"), ("register", "segment"), ("evaluate", "build")):
        if needed in stages and before not in stages:
            raise InputError(path, f"stage {needed} needs stage {before}")
    name = data.get("name", Path(path).stem if path else "pipeline")
    if not isinstance(name, str):
        raise InputError(path, f"name must be str, not {name!r}")
    parts = {s: _stage(path, s, data.get(s, {})) for s in STAGE_TYPES}
    return Pipeline(name=name, stages=tuple(stages), **parts)


def load_pipeline(path: str | os.PathLike, overrides: list[str] = ()) -> Pipeline:
    """Read and validate a pipeline file, then apply ``stage.key=value`` overrides.

    Override values are parsed as TOML values (``segment.max_error_mm=0.5``,
    ``evaluate.scenario="slide"``; a bare word is taken as a string).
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


__all__ = ["Pipeline", "load_pipeline", "parse_pipeline", "replace"]
