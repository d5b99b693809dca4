#!/usr/bin/env bash
# The prepared GPU check of issue 16 (what each part checks: bench/device_check.py). At most 8 minutes;
# on a machine without CUDA the CUDA parts are skipped, saying so. Exit status 1 when a check fails.
#   bash bench/device_check.sh [OUT.json] [--onnx-tolerance X] [--work DIR]
# Default OUT: $OUT/device_check.json where $OUT is set (the device tool), else bench/results/.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-bench/results}/device_check.json"
if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then out="$1"; shift; fi  # a first argument not an option: OUT
python="${PYTHON:-python3}"
[ -z "${PYTHON:-}" ] && [ -x .venv/bin/python ] && python=.venv/bin/python
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
timeout --signal=TERM --kill-after=10 480 "$python" bench/device_check.py --json "$out" "$@"
status=$?
[ "$status" -eq 124 ] && echo "device_check: stopped at its 8-minute limit" >&2
exit "$status"
