import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings

# CI replays a fixed set of examples, so a landing never hinges on a lucky draw; local runs
# keep exploring new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CTFIX_SHARED_DATA", ROOT.parent / "shared" / "data"))
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED_DATA / "ct").is_dir():
        pytest.skip(f"real scans not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def phantom_path() -> Path:
    return ROOT / "data" / "phantom_head.nii.gz"


def run_cli(*args, check=None, timeout=600) -> subprocess.CompletedProcess:
    """Run the installed ``ctfix`` entry point as a user would."""
    exe = Path(sys.executable).with_name("ctfix")
    proc = subprocess.run(
        [str(exe), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200"},
    )
    if check is True:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="session")
def segmented_phantom(tmp_path_factory, phantom_path):
    """``ctfix segment`` on the bundled phantom, once per session."""
    out = tmp_path_factory.mktemp("segment") / "out"
    proc = run_cli("segment", phantom_path, "-o", out, "--quiet", check=True)
    return out, proc
