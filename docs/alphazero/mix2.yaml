# companion train --preset benchmark --config docs/alphazero/mix2.yaml --out runs/mix2
# The second stage of the `mix` recipe (issue 13), warm-started from iteration 5 of the first stage
# (docs/alphazero/mix-run, itself warm-started from the shipped model). Same mission distribution; what changes
# is what proved itself in site retraining (docs/logs.md, issue 16): the Gumbel root in self-play (improved-policy
# targets instead of 16-simulation visit counts, which mostly echo the prior), one episode in eight a greedy
# demonstration (they pull the network towards the many-cheap-images regime of small calibrated priors, which
# its own search explores slowly; a first attempt with a quarter of them, stopped after 6 iterations, had learnt
# greedy's local traps on random fields too: docs/alphazero.md), and no policy target at roots with an empty
# planning ROI.
init_model: docs/alphazero/mix-run/checkpoints/iter_0005.pt
episodes: 64
root: gumbel
network:
  summary: true
  window: 15
  value_scale: 120.0
episode:
  teacher_share: 0.125
  empty_roi: policy
  mix:
    cells: [10, 40]
    budget_s: [150.0, 600.0]
    variance: [0.02, 2.0]
    lengthscale_fraction: [0.08, 0.8]
    field_alpha: [2.0, 3.5]
    edge_start: 0.5
c1_start: 4.0
delta_start: 0.3
