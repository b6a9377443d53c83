#!/usr/bin/env bash
# mypy on the package as it installs. The folders solver/, dsp/, pipelines/ and data/ are
# mapped into the package tetraloc by setuptools (package-dir), which mypy cannot read, so
# this lays out the installed tree as symbolic links under build/typecheck/ and checks
# that. Settings: [tool.mypy] in pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
tree=build/typecheck
rm -rf "$tree"
mkdir -p "$tree/tetraloc"
for f in tetraloc/*; do ln -s "../../../$f" "$tree/tetraloc/$(basename "$f")"; done
for d in solver dsp pipelines data; do ln -s "../../../$d" "$tree/tetraloc/$d"; done
cd "$tree"
exec python -m mypy --config-file ../../pyproject.toml -p tetraloc "$@"
