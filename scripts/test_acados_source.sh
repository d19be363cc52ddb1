#!/usr/bin/env bash
# Run the whole test suite against an acados built from source (acados' own install:
# ACADOS_SOURCE_DIR), in a virtual environment of its own that has no PyPI acados in it.
#
#   scripts/test_acados_source.sh [pytest args]      (make test-acados-source)
#   scripts/test_acados_source.sh --install-only     only set up its environment (.ci/run
#                                                    does that while the first suite runs)
#
# Which acados: $ACADOS_SOURCE_DIR if set (any acados >= 0.4 a user built); else the acados
# v0.6.0 release in ../shared/vendor/acados, built once per machine by its build.sh. With
# neither, it says so and exits 0 (a user's fresh clone has no ../shared).
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$HERE"
PYTHON="${PYTHON:-python3}"
VENV="${VENV_SOURCE:-.venv-acados-source}"
VENDOR="$HERE/../shared/vendor/acados/build.sh"
INSTALL_ONLY=0
if [ "${1:-}" = "--install-only" ]; then
    INSTALL_ONLY=1
    shift
fi

if [ -z "${ACADOS_SOURCE_DIR:-}" ]; then
    if [ -x "$VENDOR" ] || [ -f "$VENDOR" ]; then
        echo "test-acados-source: building (or reusing) acados v0.6.0 from ../shared/vendor/acados" >&2
        ACADOS_SOURCE_DIR="$(bash "$VENDOR" | tail -n 1)"
    else
        echo "test-acados-source: SKIPPED - ACADOS_SOURCE_DIR is not set and ../shared/vendor/acados is absent;"
        echo "  set ACADOS_SOURCE_DIR to your acados root (built with CMake + make install) to run it"
        exit 0
    fi
fi
export ACADOS_SOURCE_DIR
echo "test-acados-source: ACADOS_SOURCE_DIR=$ACADOS_SOURCE_DIR" >&2

stamp="$VENV/.l4acados-source-installed"
want="$(cat pyproject.toml constraints.txt | sha1sum | cut -c1-12) $ACADOS_SOURCE_DIR"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    rm -rf "$VENV"
    "$PYTHON" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    # everything l4acados needs except the PyPI acados (comma-deps-acados)
    deps="$("$VENV/bin/python" scripts/dependencies.py --all --without comma-deps-acados)"
    # shellcheck disable=SC2086
    "$VENV/bin/python" -m pip install --quiet -c constraints.txt $deps
    "$VENV/bin/python" -m pip install --quiet --no-deps -e .
    # acados' documented install of its Python interface
    "$VENV/bin/python" -m pip install --quiet -e "$ACADOS_SOURCE_DIR/interfaces/acados_template"
    scripts/install_l4casadi.sh "$VENV/bin/python" >/dev/null
    echo "$want" > "$stamp"
fi
if "$VENV/bin/python" -c "import acados" >/dev/null 2>&1; then
    echo "test-acados-source: error: the PyPI acados is installed in $VENV; expected none" >&2
    exit 1
fi
if [ "$INSTALL_ONLY" = 1 ]; then
    echo "test-acados-source: environment $VENV ready" >&2
    exit 0
fi
export L4ACADOS_EXPECT_ACADOS=source
"$VENV/bin/python" -m pytest -n 2 --dist loadfile "$@"
