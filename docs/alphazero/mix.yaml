# companion train --preset benchmark --config docs/alphazero/mix.yaml --out runs/mix
# One model for the missions users fly (issue 13): maps of 10-40 cells a side, budgets 150-600 s, priors over
# a wide range of variance and length scale, starts on the edge or anywhere. The network sees a 15 x 15 window
# around the vehicle plus the whole map's ROI variance pooled onto the same 15 x 15 grid (summary planes), and
# starts from the shipped model's weights (the new planes' weights at zero).
init_model: planning/alphazero/models/default.pt
episodes: 64
network:
  summary: true
  window: 15
  # v = (b / 600 s) · 120 · softplus(z): at B = 150 s the shipped (b / B) · 30 · softplus(z), other budgets scale
  value_scale: 120.0
episode:
  mix:
    cells: [10, 40]
    budget_s: [150.0, 600.0]
    variance: [0.02, 2.0]
    lengthscale_fraction: [0.08, 0.8]
    field_alpha: [2.0, 3.5]
    edge_start: 0.5
# Exploration as at the end of the shipped run: the warm-started network is no beginner.
c1_start: 4.0
delta_start: 0.3
