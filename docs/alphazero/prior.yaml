# companion train --preset benchmark --config docs/alphazero/prior.yaml --out runs/prior
# The shipped model's problem (15 x 15 cells, 150 s) on priors drawn over the range users fly (issue 13). The
# grid's losses are on short-length-scale DEMs whose calibrated variance is below the camera's noise
# (docs/evaluation.md, "Where the planners take their images"): there a 14 m image beats an 8 m one, the
# opposite of the paper's prior (σ² 1.82, every image nearly exact) the shipped model was trained on, and its
# planes (variance as P_ii / σ²) cannot tell the two apart. `prior_planes` adds the noise share of an image at
# each level and the length scale in cells (docs/alphazero.md, "The prior planes"); warm-started from the
# shipped model with their weights at zero, so iteration 0 plays as it does. One map size keeps the whole-map
# network (no summary planes), which the grid found as good as any at 25 x 25 and 40 x 40; 15 x 15 episodes
# are 5-10x cheaper than the mix's. The PUCT root of the shipped run, no greedy demonstrations: a first run
# of this recipe with the Gumbel root (improved-policy targets), stopped after 5 iterations, fell into greedy's
# traps on 15 x 15 random fields from iteration 0 on, as mix2 had (docs/alphazero.md, "The prior planes").
init_model: planning/alphazero/models/default.pt
episodes: 144
network:
  prior_planes: true
episode:
  mix:
    cells: [15, 15]
    budget_s: [150.0, 150.0]
    variance: [0.01, 2.0]
    # ℓ 3-25 m on the 37.5 m map (the grid's calibrated priors: 3.8-19 m at 15 x 15)
    lengthscale_fraction: [0.08, 0.67]
    field_alpha: [2.0, 3.5]
    edge_start: 0.5
c1_start: 4.0
delta_start: 0.3
# A fine-tune on a slow shared machine: a replay window of at most two iterations and two epochs keep an
# iteration's network update under its self-play (about 3.5 min each for 144 episodes on 2 workers).
window_max: 2
epochs: 2
