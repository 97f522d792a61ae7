problem:
  grid:
    rows: 15
    cols: 15
    resolution_m: 2.5
  budget_s: 150.0
  altitudes_m:
  - 10.0
  - 14.0
planners:
  alphazero:
    greedy_prior: 0.25
    greedy_prior_rule: fixed  # the rule of 23 December (docs/alphazero.md)

