#!/usr/bin/env bash
# The one entry point for people: sets up .venv (once, and again whenever
# requirements.txt or pyproject.toml changes) with the pinned requirements and
# evdg installed editable, then runs a subcommand.
#
#   ./run.sh setup              install only
#   ./run.sh test [pytest args] the default (fast) test suite
#   ./run.sh test-slow          the slow tests too
#   ./run.sh bench NAME         a benchmark: sim | histogram | models | train | eval | render |
#                               dataset | io | all
#   ./run.sh train [CONFIG] [FLAGS]  python -m evdg.main --config=CONFIG
#                               (default configs/joint.py: the CPU joint run)
#   ./run.sh evaluate FLAGS     python -m evdg.evaluate (--workdir=DIR | --compare DIR ...)
#   ./run.sh generate FLAGS     python -m data_pipeline.generate (--preset=small --configs=all
#                               [--splits=train,validation,test])
#   ./run.sh sweep FLAGS        python -m experiments.sweep (--config=configs/joint.py)
#   ./run.sh study FLAGS        python -m experiments.paper_study (the four models)
#   ./run.sh py ARGS...         python inside the venv
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)
VENV="$ROOT/.venv"
STAMP="$VENV/.requirements.sha256"
PY=${PYTHON:-python3}

want=$(cat requirements.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [[ ! -x "$VENV/bin/python" ]]; then
  echo "[run.sh] creating $VENV" >&2
  "$PY" -m venv "$VENV"
fi
if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "$want" ]]; then
  echo "[run.sh] installing requirements.txt and evdg (editable) into $VENV" >&2
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r requirements.txt
  # The package itself, editable: `import evdg` works from any directory.
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e .
  echo "$want" > "$STAMP"
fi

export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"

# The dataset is made by NumPy; its SIMD dispatch differs by CPU (AVX-512
# machines take other code paths for some float transcendental functions).
# Capping dispatch at x86-64-v3 (AVX2) keeps the built bytes the same on
# every x86 machine (v2 and v3 give identical datasets, measured). Set
# NPY_DISABLE_CPU_FEATURES yourself to override.
export NPY_DISABLE_CPU_FEATURES=${NPY_DISABLE_CPU_FEATURES-"X86_V4 AVX512_ICL AVX512_SPR"}

# A caching malloc for XLA:CPU: glibc hands the step's large buffers back to
# the OS every step (~10^6 page faults per 5 steps); tcmalloc or mimalloc
# keep them, ~1.5x on a CPU training step, same numbers. EVDG_ALLOCATOR =
# auto (tcmalloc if the system has it, else the mimalloc wheel of
# requirements.txt) | tcmalloc | mimalloc | glibc (no preload).
pick_allocator() {
  local want=${EVDG_ALLOCATOR:-auto} lib=""
  if [[ "$want" == auto || "$want" == tcmalloc ]]; then
    lib=$(ldconfig -p 2>/dev/null | awk '/libtcmalloc_minimal\.so\.4 /{print $NF; exit}')
    [[ -n "$lib" ]] && { echo "tcmalloc $lib"; return; }
    [[ "$want" == tcmalloc ]] && echo "[run.sh] tcmalloc not found; trying mimalloc" >&2
  fi
  if [[ "$want" != glibc ]]; then
    lib=$(ls "$VENV"/lib/python3*/site-packages/cmeel.prefix/lib/libmimalloc.so 2>/dev/null | head -1)
    [[ -n "$lib" ]] && { echo "mimalloc $lib"; return; }
  fi
  echo "glibc"
}
if [[ -z "${EVDG_ALLOCATOR_ACTIVE:-}" ]]; then
  read -r alloc_name alloc_lib <<< "$(pick_allocator)"
  if [[ -n "${alloc_lib:-}" ]]; then
    export LD_PRELOAD="$alloc_lib${LD_PRELOAD:+:$LD_PRELOAD}"
  fi
  export EVDG_ALLOCATOR_ACTIVE=$alloc_name
  echo "[run.sh] allocator: $alloc_name${alloc_lib:+ ($alloc_lib)}" >&2
fi
# A private persistent compilation cache: repeated runs skip XLA compiles.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$ROOT/.cache/jax}
PYBIN="$VENV/bin/python"

cmd=${1:-help}
shift || true
case "$cmd" in
  setup) echo "[run.sh] environment ready: $VENV" ;;
  # Two workers, one test file each at a time (module fixtures are built
  # once): XLA compiles on one core, so one process leaves the other idle.
  # EVDG_TEST_WORKERS=0 runs them in this process.
  test) exec "$PYBIN" -m pytest -q -n "${EVDG_TEST_WORKERS:-2}" --dist loadfile --durations=20 "$@" ;;
  test-slow) exec "$PYBIN" -m pytest -q -n "${EVDG_TEST_WORKERS:-2}" --dist loadfile -m "slow or not slow" "$@" ;;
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
  help|-h|--help) sed -n '2,18p' "$0" ;;
  *) echo "run.sh: unknown command '$cmd'" >&2; sed -n '2,18p' "$0" >&2; exit 2 ;;
esac
