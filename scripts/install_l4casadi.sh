#!/usr/bin/env bash
# Install L4CasADi (the comparison peer of the NN benchmark) into a Python environment.
#
#   scripts/install_l4casadi.sh [PYTHON]      (default: .venv/bin/python)
#
# l4casadi 2.0.0 on PyPI is a source package that builds a C++ library against libtorch.
# It must be built against the torch already installed (the CPU build pinned in
# constraints.txt), so: build requirements first, then --no-build-isolation, with torch pinned
# so that pip never replaces it by a CUDA build. CMake 4.x rejects the package's old
# cmake_minimum_required unless CMAKE_POLICY_VERSION_MINIMUM is set.
# Idempotent: does nothing when l4casadi already imports.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${1:-${HERE}/.venv/bin/python}"
CONSTRAINTS="${HERE}/constraints.txt"
L4CASADI_VERSION="${L4CASADI_VERSION:-2.0.0}"

if "${PYTHON}" -c "import l4casadi" >/dev/null 2>&1; then
    echo "l4casadi already installed: $("${PYTHON}" -c 'import l4casadi, importlib.metadata as m; print(m.version("l4casadi"))')"
    exit 0
fi

"${PYTHON}" -c "import torch" || {
    echo "error: expected torch in ${PYTHON}'s environment (pip install -c ${CONSTRAINTS} torch), got none" >&2
    exit 1
}

"${PYTHON}" -m pip install --quiet -c "${CONSTRAINTS}" setuptools scikit-build cmake ninja
CMAKE_POLICY_VERSION_MINIMUM=3.5 "${PYTHON}" -m pip install --no-build-isolation \
    -c "${CONSTRAINTS}" "l4casadi==${L4CASADI_VERSION}"
"${PYTHON}" -c "import l4casadi; print('l4casadi', l4casadi.__file__)"
