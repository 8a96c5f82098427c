#!/usr/bin/env bash
# Create a Python 3.12 virtual environment at $1 (default .venv).
set -euo pipefail
venv=${1:-.venv}
candidates=()
if command -v pyenv >/dev/null 2>&1; then
  for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.|$)' | sort -V -r); do
    candidates+=("$(pyenv root)/versions/$v/bin/python3.12")
  done
fi
candidates+=(python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12 python3)
for py in "${candidates[@]}"; do
  if command -v "$py" >/dev/null 2>&1 && "$py" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' 2>/dev/null; then
    echo "make_venv: using $py ($("$py" --version))"
    "$py" -m venv "$venv"
    exit 0
  fi
done
echo "make_venv: no Python 3.12 found. lerobot 0.6 needs Python >= 3.12: install it (e.g. 'pyenv install 3.12') and rerun." >&2
exit 1
