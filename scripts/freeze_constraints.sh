#!/usr/bin/env bash
# Write constraints.txt: the exact version of every package in the venv ($1, default .venv), as pip
# constraints. Run it (`make constraints`) after a dependency change once `make test` passes; commit the file.
set -euo pipefail
venv=${1:-.venv}
py="$venv/bin/python"
if [ ! -x "$py" ]; then
  echo "freeze_constraints: no venv at $venv; run 'make venv' first" >&2
  exit 1
fi
out=constraints.txt
tmp="$out.tmp"
{
  echo "# Exact versions that 'make test' passes with: pip constraints for reproducible installs."
  echo "# pyproject.toml keeps the version ranges; this file pins one tested set of them."
  echo "# Used by make: pip install -c constraints.txt -e '.[test]' (the venv re-installs when this file changes)."
  echo "# Made by scripts/freeze_constraints.sh ('make constraints') with"
  echo "#   $py -m pip freeze --all --exclude-editable"
  echo "# from $("$py" --version 2>&1) on $(uname -sm), $(date -u +%Y-%m-%d)."
  echo "# Regenerate: change pyproject.toml, install it, check 'make test' passes, then run 'make constraints'."
  "$py" -m pip freeze --all --exclude-editable
} > "$tmp"
mv "$tmp" "$out"
echo "freeze_constraints: wrote $(grep -cv '^#' "$out") pins to $out"
