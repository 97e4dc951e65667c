#!/usr/bin/env bash
# Mutation testing (mutmut) of the modules that move or stop the arm and compute its numbers.
# Not part of the normal test run: it takes minutes per module.
#
#   scripts/mutation.sh                              # every module in scripts/mutation_targets.txt
#   scripts/mutation.sh dhlearn/kinematics/dh.py     # a subset
#   scripts/mutation.sh --jobs 1 --keep dhlearn/protocol/cobs.py
#
# Each module is mutated in its own copy of the tree under .mutation/ and its mutants run only
# against the test files paired with it in scripts/mutation_targets.txt, with mutmut's per-mutant
# timeout ([tool.mutmut] in pyproject.toml). Writes benchmarks/results/mutation.md (and .json);
# survivors are explained in scripts/mutation_notes.toml and scripts/mutation_notes.d/*.toml. Needs the `mutation` extra:
#   pip install -e ".[dev,mutation]"
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
"$PY" -c "import mutmut" 2>/dev/null || { echo "mutation: mutmut is not installed; pip install -e '.[mutation]'" >&2; exit 2; }
# bounded priority: the machine is shared
exec nice -n 5 "$PY" scripts/mutation_run.py "$@"
