"""Dependencies point one way: no module imports from a stage that runs after it."""

import ast
from pathlib import Path

from conftest import ROOT

# Wings in pipeline order; a module may import its own wing and the ones before it.
WINGS = [
    {"errors", "atomic", "bounds", "config", "manifest", "stage", "union_find", "volume", "mesh", "process", "text"},
    {"ct"},
    {"structures"},
    {"covtree"},
    {"register"},
    {"runtime"},
    {"sim"},
    {"service"},
    {"pipeline"},
]
RUNTIME = {"runtime", "sim", "service"}
# The CT chain's own steps, in the order they run.
CT_STEPS = [
    "hu",
    "image_file",
    "dicom",
    "ingest",
    "phantom",
    "runs",
    "segment",
    "surface",
    "deviation",
    "repair",
    "qa",
    "chain",
]


def _level(wing: str) -> int:
    return next(i for i, names in enumerate(WINGS) if wing in names)


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ctfix."):
            yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("ctfix."))


def test_no_module_imports_a_later_stage():
    problems = []
    for path in sorted((ROOT / "ctfix").rglob("*.py")):
        rel = path.relative_to(ROOT / "ctfix").with_suffix("").parts
        wing = rel[0]
        if wing == "__init__":
            continue
        for module in _imports(path):
            target = module.split(".")[1]
            if _level(target) > _level(wing):
                problems.append(f"{'/'.join(rel)} imports {module}")
            if wing in RUNTIME and target == "ct":
                problems.append(f"{'/'.join(rel)} (runtime) imports the CT wing: {module}")
            if wing == "ct" and target == "ct" and len(rel) > 1 and len(module.split(".")) > 2:
                here, there = rel[1], module.split(".")[2]
                if here in CT_STEPS and there in CT_STEPS and CT_STEPS.index(there) > CT_STEPS.index(here):
                    problems.append(f"ct/{here} imports the later step {module}")
    assert not problems, problems


def test_every_ct_module_is_placed():
    names = {p.stem for p in (ROOT / "ctfix" / "ct").glob("*.py")} - {"__init__"}
    assert names <= set(CT_STEPS), names - set(CT_STEPS)
