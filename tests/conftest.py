import contextlib
import fcntl
import io
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings

# Example counts per profile; a test asks for its share with :func:`examples`. `make test`
# and CI replay a fixed set ("ci", derandomized), so the README's test command gives the same
# answer on every machine and no run hinges on a lucky draw; HYPOTHESIS_PROFILE=dev explores
# new examples each time (a developer's search for edge cases).
PROFILE_EXAMPLES = {"ci": 100, "dev": 100}
settings.register_profile("ci", max_examples=PROFILE_EXAMPLES["ci"], deadline=None, derandomize=True, print_blob=True)
settings.register_profile("dev", max_examples=PROFILE_EXAMPLES["dev"], deadline=None, print_blob=True)
PROFILE = os.environ.get("HYPOTHESIS_PROFILE") or "ci"
settings.load_profile(PROFILE)

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CTFIX_SHARED_DATA", ROOT.parent / "shared" / "data"))
sys.path.insert(0, str(Path(__file__).parent))


def examples(weight: int) -> int:
    """Examples for a property test that runs ``weight`` of them per 100 of the profile's
    ``max_examples`` (cheap properties more, costly ones fewer)."""
    return max(1, round(weight * settings.default.max_examples / 100))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED_DATA / "ct").is_dir():
        pytest.skip(f"real scans not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def phantom_path() -> Path:
    return ROOT / "data" / "phantom_head.nii.gz"


@contextlib.contextmanager
def _captured_fds():
    """Everything written to file descriptors 1 and 2 (Python's and C libraries'), as
    ``[stdout, stderr]`` once the block ends."""
    result = ["", ""]
    saved_streams = sys.stdout, sys.stderr
    for stream in saved_streams:
        stream.flush()
    saved_fds = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        sys.stdout = io.TextIOWrapper(open(1, "wb", closefd=False), encoding="utf-8", write_through=True)
        sys.stderr = io.TextIOWrapper(open(2, "wb", closefd=False), encoding="utf-8", write_through=True)
        try:
            yield result
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            sys.stdout, sys.stderr = saved_streams
            os.dup2(saved_fds[0], 1)
            os.dup2(saved_fds[1], 2)
            for fd in saved_fds:
                os.close(fd)
            for i, f in enumerate((out, err)):
                f.seek(0)
                result[i] = f.read().decode("utf-8", "replace")


# Wide enough that no message wraps.
CONSOLE_COLUMNS = 200


def run_cli(*args, check=None, timeout=600, isolated=False) -> subprocess.CompletedProcess:
    """``ctfix ARGS``: its exit code, stdout and stderr.

    By default the command runs in this process (``ctfix_cli.main.main``, with file
    descriptors 1 and 2 captured, so C libraries' output counts too): a child process would
    spend seconds importing and loading compiled kernels before doing anything. With
    ``isolated=True`` it runs as a user runs it, the installed entry point in a child
    process: for tests where the process is the point (signals, exit codes of a fresh
    interpreter, environment variables read at start).
    """
    argv = ["ctfix", *map(str, args)]
    if isolated:
        exe = Path(sys.executable).with_name("ctfix")
        env = {**os.environ, "COLUMNS": str(CONSOLE_COLUMNS)}
        proc = subprocess.run([str(exe), *argv[1:]], capture_output=True, text=True, timeout=timeout, env=env)
    else:
        from ctfix_cli.main import main
        from ctfix_cli.report import err_console, out_console

        err_console.width = out_console.width = CONSOLE_COLUMNS

        saved_argv, sys.argv = sys.argv, argv
        try:
            with _captured_fds() as output:
                try:
                    main()
                    code = 0
                except SystemExit as exc:
                    code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        finally:
            sys.argv = saved_argv
        proc = subprocess.CompletedProcess(argv, code, *output)
    if check is True:
        assert proc.returncode == 0, proc.stderr
    return proc


def built_once(tmp_path_factory, name: str, build) -> Path:
    """A folder made by ``build(folder)`` once per test session, shared by every xdist
    worker: the first to ask builds it under a file lock, the others wait and reuse it.
    A build that failed fails every test that asks for it, with its message, without
    building again. Users must not modify it (copy it first).

    The folder is under the session's temporary root (the parent of each worker's
    ``basetemp``), so every session starts empty.
    """
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "built_once"
    root.mkdir(exist_ok=True)
    folder, failed = root / name, root / f"{name}.failed"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if failed.exists():
            pytest.fail(f"building {name} failed earlier in this session: {failed.read_text()}")
        if not (root / f"{name}.done").exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            try:
                build(folder)
            except BaseException as exc:
                failed.write_text(f"{type(exc).__name__}: {exc}"[:4000])
                raise
            (root / f"{name}.done").touch()
    return folder


# The default pipeline on the bundled phantom (what `make demo` runs first), with a short
# simulation: its segment stage is `ctfix segment` with the default options.
DEFAULT_RUN_ARGS = ["--set", "evaluate.duration_s=0.3"]


@pytest.fixture(scope="session")
def default_run(tmp_path_factory, phantom_path) -> Path:
    """``ctfix run pipelines/default.toml`` on the phantom, once per session: the run folder."""

    def build(folder):
        run_cli("run", ROOT / "pipelines" / "default.toml", phantom_path, "-o", folder, *DEFAULT_RUN_ARGS, check=True)

    return built_once(tmp_path_factory, "default_run", build)


@pytest.fixture(scope="session")
def segmented_phantom(default_run):
    """The bundled phantom through the CT chain with the default options, once per session:
    ``(folder, None)``, the default run's ``segment`` folder."""
    return default_run / "segment", None


MASTOIDECTOMY = ROOT / "pipelines" / "mastoidectomy.toml"
PHANTOM_SEGMENTATION = ROOT / "data" / "phantom_head_structures.seg.nrrd"


@pytest.fixture(scope="session")
def mastoid_run(tmp_path_factory, phantom_path):
    """``ctfix run pipelines/mastoidectomy.toml`` on the phantom and its structures, as
    `make demo` runs it, once per session: ``(folder, per-stage report)``."""

    def build(folder):
        args = ["run", MASTOIDECTOMY, phantom_path, "--segmentation", PHANTOM_SEGMENTATION, "-o", folder, "--json"]
        (folder.parent / "mastoid_run.json").write_text(run_cli(*args, check=True).stdout)

    folder = built_once(tmp_path_factory, "mastoid_run", build)
    import json

    return folder, json.loads((folder.parent / "mastoid_run.json").read_text())
