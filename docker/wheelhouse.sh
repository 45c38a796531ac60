#!/bin/bash
# Fill docker/wheelhouse/ with wheels of the package's dependencies at the versions of the active Python
# environment (and setuptools, the build backend), so that docker/Dockerfile installs offline, the same
# numerical libraries as the host's runs (a lockstep run in the container then gives the host's metrics).
#
#   . .venv/bin/activate && docker/wheelhouse.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=docker/wheelhouse
pins=$(mktemp)
trap 'rm -f "$pins"' EXIT
python -m pip freeze --exclude-editable >"$pins"  # setuptools and pip: the build's own
python -m pip wheel --quiet --wheel-dir "$out" --find-links "$out" --constraint "$pins" . 'setuptools>=77'
rm -f "$out"/edmpc_sil-*.whl  # the package itself is installed from the sources the image copies
echo "wheelhouse: $(ls "$out"/*.whl | wc -l) wheels in $out"
