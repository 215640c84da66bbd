#!/usr/bin/env bash
# The one entry point for people: sets up .venv (once, and again whenever
# requirements.txt changes), then runs a subcommand.
#
#   ./run.sh setup              install only
#   ./run.sh test [pytest args] the default (fast) test suite
#   ./run.sh test-slow          the slow tests too
#   ./run.sh bench NAME         a benchmark: sim | histogram | models | train | render |
#                               dataset | io | all
#   ./run.sh train [CONFIG] [FLAGS]  python -m evdg.main --config=CONFIG
#                               (default configs/joint.py: the CPU joint run)
#   ./run.sh evaluate FLAGS     python -m evdg.evaluate (--workdir=DIR | --compare DIR ...)
#   ./run.sh generate FLAGS     python -m data_pipeline.generate (--preset=small --configs=all)
#   ./run.sh sweep FLAGS        python -m experiments.sweep (--config=configs/joint.py)
#   ./run.sh study FLAGS        python -m experiments.paper_study (the four models)
#   ./run.sh py ARGS...         python inside the venv
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)
VENV="$ROOT/.venv"
STAMP="$VENV/.requirements.sha256"
PY=${PYTHON:-python3}

want=$(sha256sum requirements.txt | cut -d' ' -f1)
if [[ ! -x "$VENV/bin/python" ]]; then
  echo "[run.sh] creating $VENV" >&2
  "$PY" -m venv "$VENV"
fi
if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "$want" ]]; then
  echo "[run.sh] installing requirements.txt into $VENV" >&2
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r requirements.txt
  echo "$want" > "$STAMP"
fi

export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
# A private persistent compilation cache: repeated runs skip XLA compiles.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$ROOT/.cache/jax}
PYBIN="$VENV/bin/python"

cmd=${1:-help}
shift || true
case "$cmd" in
  setup) echo "[run.sh] environment ready: $VENV" ;;
  test) exec "$PYBIN" -m pytest -q "$@" ;;
  test-slow) exec "$PYBIN" -m pytest -q -m "slow or not slow" "$@" ;;
  bench)
    name=${1:-all}; shift || true
    if [[ "$name" == all ]]; then
      for b in benchmarks/bench_*.py; do "$PYBIN" "$b" "$@"; done
    else
      exec "$PYBIN" "benchmarks/bench_${name}.py" "$@"
    fi ;;
  train)
    config=${1:-configs/joint.py}; shift || true
    exec "$PYBIN" -m evdg.main --config="$config" "$@" ;;
  evaluate) exec "$PYBIN" -m evdg.evaluate "$@" ;;
  generate) exec "$PYBIN" -m data_pipeline.generate "$@" ;;
  sweep) exec "$PYBIN" -m experiments.sweep "$@" ;;
  study) exec "$PYBIN" -m experiments.paper_study "$@" ;;
  py) exec "$PYBIN" "$@" ;;
  help|-h|--help) sed -n '2,16p' "$0" ;;
  *) echo "run.sh: unknown command '$cmd'" >&2; sed -n '2,16p' "$0" >&2; exit 2 ;;
esac
