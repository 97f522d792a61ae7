# companion train --preset benchmark --config docs/alphazero/lattice10.yaml --out runs/lattice10
# The shipped model's problem (15 x 15 cells, 150 s) on the 10 / 14 m lattice: the lower level at the camera's
# highest full-resolution altitude, which the short-length-scale DEMs reward (docs/evaluation.md, "The
# short-length-scale DEMs without the lattice and without the clock": CMA-ES, uncharged, leads both 15 x 15
# DEMs with 30-58 % of its images at 9-10 m; greedy on 10 / 14 m goes below it). Warm-started from the shipped
# model (same architecture: its level planes now mean 10 and 14 m); priors drawn per episode over the range of
# prior.yaml (sigma^2 log-uniform 0.01-2, l 3-25 m). PUCT root: Gumbel self-play targets taught greedy's traps
# three times (docs/alphazero.md, "The prior planes"). A short probe with the last of issue 13's training CPU.
init_model: planning/alphazero/models/default.pt
episodes: 144
altitudes_m: [10.0, 14.0]
episode:
  mix:
    cells: [15, 15]
    budget_s: [150.0, 150.0]
    variance: [0.01, 2.0]
    lengthscale_fraction: [0.08, 0.67]
    field_alpha: [2.0, 3.5]
    edge_start: 0.5
c1_start: 4.0
delta_start: 0.3
window_max: 2
epochs: 2
