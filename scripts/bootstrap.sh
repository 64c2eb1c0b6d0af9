#!/usr/bin/env bash
# Make .venv ready: system library for Open3D, uv, then the locked environment (uv.lock)
# with the dev and bench extras, and numba's cache filled by a tiny pipeline run.
#
#   scripts/bootstrap.sh            .venv from uv.lock (what make demo, make test and CI use)
#   scripts/bootstrap.sh --latest   .venv-latest with the newest releases pyproject.toml allows
#   scripts/bootstrap.sh --uv       print the path of a uv that reads uv.lock (installed if missing)
#
# Idempotent; every failure ends with one line saying what to do.
set -euo pipefail
cd "$(dirname "$0")/.."

die() { echo "bootstrap: $*" >&2; exit 1; }

PYTHON=${PYTHON:-python3}
# uv.lock's format is read by uv 0.13 and later.
UV_REQUIREMENT="uv>=0.13"
# uv would otherwise fetch a Python build from GitHub when it finds none it likes.
export UV_PYTHON_DOWNLOADS=never
# Bytecode compiled once at install: where PYTHONDONTWRITEBYTECODE is set (it is on the
# machine this was measured on) every ctfix process would otherwise recompile every module
# it imports, about 4 s of CPU before a command starts.
export UV_COMPILE_BYTECODE=1

command -v "$PYTHON" >/dev/null || die "python3 not found; install Python >= 3.11"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
    || die "Python >= 3.11 required, found $("$PYTHON" --version 2>&1)"

# A uv that reads uv.lock: the one on PATH if recent enough, else one installed from PyPI
# into .tools (a small venv of its own, so the system Python is not touched).
find_uv() {
    local candidate
    for candidate in "$(command -v uv || true)" .tools/bin/uv; do
        [ -n "$candidate" ] && [ -x "$candidate" ] || continue
        if "$PYTHON" - "$("$candidate" --version 2>/dev/null | awk '{print $2}')" <<'EOF'
import sys
parts = (sys.argv[1] or "0").split(".")[:2]
sys.exit(tuple(int(p) for p in parts) < (0, 13))
EOF
        then
            echo "$candidate"
            return 0
        fi
    done
    return 1
}

ensure_uv() {
    UV=$(find_uv) && return 0
    echo "bootstrap: installing uv from PyPI into .tools" >&2
    [ -x .tools/bin/python ] || "$PYTHON" -m venv .tools >&2 \
        || die "could not create .tools (on Debian/Ubuntu: apt-get install python3-venv)"
    .tools/bin/python -m pip install -q --upgrade "$UV_REQUIREMENT" >&2 \
        || die "pip install '$UV_REQUIREMENT' failed (no access to PyPI?)"
    UV=$(find_uv) || die "uv installed in .tools does not run; remove .tools and retry"
}

if [ "${1:-}" = "--uv" ]; then
    ensure_uv
    echo "$UV"
    exit 0
fi

# Open3D's wheel links against libusb-1.0 but does not ship it.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "bootstrap: installing libusb-1.0-0 (needed by Open3D)"
        apt-get update -qq >/dev/null || die "apt-get update failed; install libusb-1.0-0 by hand"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null \
            || die "apt-get install libusb-1.0-0 failed; install it by hand"
    else
        die "the system library libusb-1.0-0 is missing (Open3D needs it): run 'sudo apt-get install libusb-1.0-0'"
    fi
fi

# Headless Chromium checks the HTML report in the tests; without it that test skips.
if ! command -v chromium >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing chromium (for the report test)"
    { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 \
        || { apt-get update -qq >/dev/null 2>&1 \
             && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1; }; } \
        || echo "bootstrap: chromium could not be installed; the report test will skip" >&2
fi

ensure_uv

if [ "${1:-}" = "--latest" ]; then
    # Not the lock: the newest releases pyproject.toml allows, in an environment of their own.
    rm -rf .venv-latest
    "$UV" venv -q --python "$PYTHON" .venv-latest || die "uv venv .venv-latest failed"
    "$UV" pip install -q --python .venv-latest/bin/python --upgrade -e ".[dev,bench]" \
        || die "uv pip install of the newest releases failed (see the output above)"
    .venv-latest/bin/python -c "import open3d" 2>/dev/null || die "open3d does not import in .venv-latest"
    .venv-latest/bin/python -m compileall -q ctfix cli >/dev/null || die "compileall ctfix cli failed"
    .venv-latest/bin/python scripts/warm_up.py || die "the warm-up pipeline failed in .venv-latest"
    exit 0
fi

# Exactly the versions in uv.lock; an out-of-date lock is an error, not a silent re-resolve.
UV_PROJECT_ENVIRONMENT=.venv "$UV" sync -q --locked --python "$PYTHON" --extra dev --extra bench \
    || die "uv sync --locked failed (uv.lock out of date with pyproject.toml? run 'make lock')"
.venv/bin/python -c "import open3d" 2>/dev/null || die "open3d does not import in .venv; check libusb-1.0-0"
.venv/bin/python -m compileall -q ctfix cli >/dev/null || die "compileall ctfix cli failed"
# numba compiles each kernel on first use (over a minute for the demo); a tiny run of both
# bundled pipelines compiles them once here and leaves them in numba's cache.
echo "bootstrap: compiling the numba kernels (a tiny run of the bundled pipelines)"
.venv/bin/python scripts/warm_up.py || die "the warm-up pipeline failed (see the output above)"
touch .venv/.ctfix-installed
