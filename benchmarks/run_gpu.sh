#!/usr/bin/env bash
# The GPU benchmark of issue 16, as one prepared script: run it unchanged on any machine with an
# NVIDIA GPU and JAX's CUDA build, from the repository root.
#
#     bash benchmarks/run_gpu.sh [OUT_DIR]            # default OUT_DIR: ${OUT:-gpu-results}
#
# Install: with network, it makes a venv and installs the package with jax[cuda12]; without network
# (a lent device machine), set WHEELS=DIR to a folder of wheels (jax, jaxlib, the jax-cuda12 plugin and
# the package's dependencies) or run it in an environment that already has them (SKIP_INSTALL=1).
# It writes, under OUT_DIR: nvidia-smi.txt, env.txt, and per measurement its printed table and JSON rows:
#   rhs-hydro-solid.txt    hydro and solid RHS at 1e5 and 1e6 particles, float32: particle-updates/s,
#                          one list build, reverse mode of one RHS (bench_hydro.py; target >= 1e8
#                          particle-updates/s for the hydro RHS at 1e6 on an H100-class card)
#   seed-1e5.txt           the seed case at 1e5 target particles for 0.05 s, float64 (bench_impact.py)
#   gradient.txt           one loss + gradient against the forward run (bench_gradient.py)
#   lockstep.txt           8 impacts of 1e4 particles stepped as one batch against one after another
#                          (bench_lockstep.py; issue 18's target: >= 3x the sequential throughput)
# Budget: the steps' timeouts add to 14 minutes, plus the install; it has not run on a GPU yet.
set -uo pipefail
OUT_DIR=${1:-${OUT:-gpu-results}}
mkdir -p "$OUT_DIR"
cd "$(dirname "$0")/.."

if [ "${SKIP_INSTALL:-0}" != "1" ]; then
    python3 -m venv .gpu-venv && . .gpu-venv/bin/activate
    if [ -n "${WHEELS:-}" ]; then
        pip install -q --no-index --find-links "$WHEELS" -e . jax-cuda12-plugin
    else
        pip install -q -e . "jax[cuda12]"
    fi
fi

{ nvidia-smi || echo "nvidia-smi: not available"; } > "$OUT_DIR/nvidia-smi.txt" 2>&1
python - > "$OUT_DIR/env.txt" 2>&1 <<'EOF'
import jax, platform
print("jax", jax.__version__, "backend", jax.default_backend(), "devices", jax.devices())
print(platform.platform())
EOF
cat "$OUT_DIR/env.txt"
if ! grep -q "backend gpu" "$OUT_DIR/env.txt"; then
    echo "run_gpu.sh: JAX sees no GPU (see $OUT_DIR/env.txt); the figures would be CPU figures" >&2
    exit 2
fi

step() {  # step NAME TIMEOUT_S COMMAND... : one measurement, its output to OUT_DIR/NAME.txt
    local name=$1 limit=$2; shift 2
    echo "== $name" >&2
    timeout "$limit" "$@" > "$OUT_DIR/$name.txt" 2> "$OUT_DIR/$name.err" \
        || echo "run_gpu.sh: $name failed or timed out (rc $?), see $OUT_DIR/$name.err" >&2
}

step rhs-hydro-solid 240 python benchmarks/bench_hydro.py --n 100000 1000000 --model both --steps 10
step seed-1e5 240 python benchmarks/bench_impact.py --particles 100000 --end-time 0.05
step gradient 120 python benchmarks/bench_gradient.py --particles 2000 --end-time 0.02 --steps 16 64
step lockstep 240 python benchmarks/bench_lockstep.py --members 8 --particles 10000 --end-time 0.02
echo "results in $OUT_DIR" >&2
