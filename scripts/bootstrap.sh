#!/usr/bin/env bash
# Make .venv ready: system library for Open3D, then the package with its dev extras.
# Idempotent; every failure ends with one line saying what to do.
set -euo pipefail
cd "$(dirname "$0")/.."

die() { echo "bootstrap: $*" >&2; exit 1; }

PYTHON=${PYTHON:-python3}
command -v "$PYTHON" >/dev/null || die "python3 not found; install Python >= 3.11"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
    || die "Python >= 3.11 required, found $("$PYTHON" --version 2>&1)"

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

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv || die "could not create .venv (on Debian/Ubuntu: apt-get install python3-venv)"
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null || die "pip upgrade failed (no access to PyPI?)"
.venv/bin/python -m pip install -q -e ".[dev]" || die "pip install -e .[dev] failed (see the pip output above)"
.venv/bin/python -c "import open3d" 2>/dev/null || die "open3d does not import in .venv; check libusb-1.0-0"
touch .venv/.ctfix-installed
