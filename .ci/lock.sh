#!/usr/bin/env bash
# Regenerates requirements-lock.txt: the exact versions a fresh runtime-only install resolves today
# (the README's first command, `pip install -e .`, no extras). .ci/run's first stage makes the same venv
# and prints how it differs from the committed lock. One line from the repo root: bash .ci/lock.sh
set -euo pipefail
cd "$(dirname "$0")/.."
v=$(mktemp -d)/v
python3 -m venv "$v"
"$v/bin/python" -m pip install -q --upgrade pip
"$v/bin/python" -m pip install -q -e .
{ echo "# Exact versions of a runtime-only install (pip install -e .), $(date -u +%F), Python $("$v/bin/python" -c 'import platform; print(platform.python_version())'), $(uname -m)."
  echo "# Use: pip install -e . -c requirements-lock.txt    Regenerate: bash .ci/lock.sh"
  "$v/bin/python" -m pip freeze --exclude-editable | grep -v '^-e ' ; } > requirements-lock.txt
echo "wrote requirements-lock.txt ($(grep -vc '^#' requirements-lock.txt) packages)"
