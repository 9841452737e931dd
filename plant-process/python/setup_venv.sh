#!/usr/bin/env bash
# Create (or reuse) the virtual environment of the external Python plant and install its
# requirements.
#
#   plant-process/python/setup_venv.sh [VENV_DIR]
#
# VENV_DIR defaults to $MADRPC_PLANT_VENV, else <repo root>/.venv-plant. Needs Python >= 3.11
# (`python3`, or $PYTHON) with the venv module and pip. Idempotent: an existing venv whose
# iceoryx2 is already the pinned version is reused without touching the network. Prints the
# venv's python interpreter path as the last line of stdout.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${1:-${MADRPC_PLANT_VENV:-$root/.venv-plant}}"
python="${PYTHON:-python3}"
req="$here/requirements.txt"

if ! "$python" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
    echo "setup_venv.sh: $python is $("$python" --version 2>&1); Python >= 3.11 is required (tomllib)" >&2
    exit 1
fi

pinned="$(sed -n 's/^iceoryx2==\([^ ]*\).*/\1/p' "$req")"
vpy="$venv/bin/python"

if [ -x "$vpy" ] && "$vpy" - "$pinned" <<'PY' 2>/dev/null
import sys
from importlib.metadata import version
sys.exit(0 if version("iceoryx2") == sys.argv[1] else 1)
PY
then
    echo "setup_venv.sh: reusing $venv (iceoryx2 $pinned)" >&2
else
    echo "setup_venv.sh: creating $venv" >&2
    "$python" -m venv "$venv"
    # the venv ignores itself (like Python 3.13's venv does), wherever it lives
    printf '*\n' > "$venv/.gitignore"
    "$vpy" -m pip install --disable-pip-version-check --quiet -r "$req" >&2
fi

# the ABI self-check (sizes, offsets, fingerprint) and the import of iceoryx2
"$vpy" -c "import sys; sys.path.insert(0, '$here'); import madrpc_wire, iceoryx2" >&2
echo "$vpy"
