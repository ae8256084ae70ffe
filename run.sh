#!/usr/bin/env bash
# Stimulus Studio: set up (idempotent) and run.
#   ./run.sh demo        set up, then open the studio on its bundled demo session
#   ./run.sh test        set up, then run the test suite (under Xvfb when available, on two
#                        worker processes: docs/dev/testing.md)
#   ./run.sh setup       only set up (system packages when root, .venv, editable install)
#   ./run.sh studio ARGS run the `studio` command with ARGS
set -euo pipefail
cd "$(dirname "$0")"

APT_PACKAGES="libgl1 libegl1 libgl1-mesa-dri libegl-mesa0 libxkbcommon0 libxkbcommon-x11-0 \
libglib2.0-0 libfontconfig1 libdbus-1-3 libxcb-cursor0 libxcb-icccm4 libxcb-keysyms1 \
libxcb-shape0 libxcb-randr0 libxcb-render-util0 libxcb-image0 xvfb xauth"
PY=${PYTHON:-python3}

setup_system() {
    local missing=""
    for p in $APT_PACKAGES; do
        dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
    done
    [ -z "$missing" ] && return 0
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "[setup] installing system packages:$missing"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
    else
        echo "[setup] missing system packages:$missing" >&2
        echo "[setup] run: sudo apt-get install$missing" >&2
    fi
}

setup_python() {
    if [ ! -x .venv/bin/python ]; then
        echo "[setup] creating .venv"
        "$PY" -m venv .venv
    fi
    local stamp=.venv/.studio-installed
    if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
        echo "[setup] installing studio and its dependencies into .venv"
        .venv/bin/python -m pip install -q --upgrade pip
        .venv/bin/python -m pip install -q -e ".[test,autolandmark]"
        touch "$stamp"
    fi
}

setup() { setup_system; setup_python; }

cmd=${1:-demo}
shift || true
case "$cmd" in
    setup) setup ;;
    demo)
        setup
        if [ -z "${DISPLAY:-}" ] && [ -z "${WAYLAND_DISPLAY:-}" ] && command -v xvfb-run >/dev/null; then
            echo "[demo] no display found: starting under xvfb-run (use --screenshot FILE to see it)"
            exec xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/studio --demo "$@"
        fi
        exec .venv/bin/studio --demo "$@"
        ;;
    test)
        setup
        export QT_QPA_PLATFORM=${QT_QPA_PLATFORM:-offscreen}
        # two worker processes (pytest-xdist), each file on one worker so module fixtures
        # are built once (docs/dev/testing.md); STUDIO_TEST_WORKERS=0 runs in this process,
        # and a -n of your own (./run.sh test -n 4) wins over it. --no-loadscope-reorder:
        # the files go out in the order tests/conftest.py gives them (heaviest first).
        par=(-n "${STUDIO_TEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder)
        if command -v xvfb-run >/dev/null; then
            exec xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python -m pytest "${par[@]}" "$@"
        fi
        exec .venv/bin/python -m pytest "${par[@]}" "$@"
        ;;
    studio) setup; exec .venv/bin/studio "$@" ;;
    *) echo "usage: ./run.sh [demo|test|setup|studio ARGS]" >&2; exit 2 ;;
esac
