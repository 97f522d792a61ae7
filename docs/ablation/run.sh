#!/usr/bin/env bash
# Train every ablation variant with the same budget (ITERATIONS × 48 episodes, ablation preset, seeds 0 and 1;
# covariance-input, 5× slower to train, with seed 0 only), then evaluate each
# on the same 10 paired repetitions, with greedy and CMA-ES on the same repetitions for reference.
# Usage: docs/ablation/run.sh [ITERATIONS] [OUT]    (a killed run continues where it stopped)
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
iterations=${1:-8}
out=${2:-runs/ablation}
variants="full fixed-window fixed-exploration no-forced-playouts no-global-pooling ratio-reward covariance-input"
runs=""
train() {  # train VARIANT RUN_NAME SEED
    if [ -f "$out/$2/run.yaml" ]; then
        .venv/bin/companion train --preset ablation --iterations "$iterations" --out "$out/$2" --resume --no-progress
    else
        .venv/bin/companion train --preset ablation --iterations "$iterations" --out "$out/$2" \
            --config "docs/ablation/$1.yaml" --seed "$3" --no-progress
    fi
    runs="$runs $2"
}
for v in $variants; do train "$v" "$v" 0; done
for v in ${variants% covariance-input}; do train "$v" "$v-seed1" 1; done
for r in $runs; do
    printf 'planners:\n  alphazero: {model: %s}\n' "$out/$r/model.pt" > "$out/$r/evaluate.yaml"
    .venv/bin/companion evaluate --prior paper --preset ablation --planners alphazero --repetitions 10 --seed 1 \
        --config "$out/$r/evaluate.yaml" --out "$out/$r/evaluation" --no-progress
done
.venv/bin/companion evaluate --prior paper --preset ablation --planners greedy,cmaes --repetitions 10 --seed 1 \
    --out "$out/baselines" --no-progress
