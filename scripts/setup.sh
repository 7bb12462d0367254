#!/usr/bin/env bash
# Sets up a fresh machine for lirafusion: system packages (apt, when root), a virtual environment
# in .venv, and the package with its test extras. Idempotent: a second run checks stamps and exits
# in about a second.
set -euo pipefail
cd "$(dirname "$0")/.."

# libusb: Open3D will not import without it. Vulkan (lavapipe): Open3D's OffscreenRenderer.
# xvfb: the desktop viewer's test. chromium: the real-browser test (never `playwright install`).
# g++: the native sparse-conv ops (lirafusion/native) compile here once per machine.
APT_PACKAGES=(libusb-1.0-0 libvulkan1 mesa-vulkan-drivers libegl1 libgl1 libosmesa6 libgomp1 xvfb chromium g++)

missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    if [[ $(id -u) -eq 0 ]]; then
        echo "setup: installing system packages: ${missing[*]}" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq >/dev/null
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "setup: not root, skipping system packages (missing: ${missing[*]}); rendering or browser tests may be skipped" >&2
    fi
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[[ -x .venv/bin/python ]] || "$PY" -m venv .venv

stamp=.venv/.lirafusion-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [[ ! -f $stamp || $(cat "$stamp") != "$want" ]]; then
    echo "setup: installing the package into .venv" >&2
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[test]"
    echo "$want" > "$stamp"
fi

# The native sparse-conv ops: ~1 min on two cores the first time, then a file check. Without a
# compiler the package still works, on the slower pure-torch path (lirafusion/native/__init__.py).
if ! .venv/bin/python -m lirafusion.native build; then
    echo "setup: the native sparse ops did not build; sparse convs will use the pure-torch path" >&2
fi
