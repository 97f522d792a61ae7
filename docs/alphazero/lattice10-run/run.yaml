preset: benchmark
config:
  seed: 0
  episodes: 144
  workers: 2
  engine: auto
  simulations: 16
  leaf_batch: 1
  max_depth: 8
  c2: 10000.0
  c1_start: 4.0
  c1_decay: 0.8
  c1_min: 4.0
  dirichlet_epsilon: 0.25
  delta_start: 0.3
  delta_decay: 0.8
  delta_min: 0.3
  forced_playouts: true
  forced_k: 2.0
  root: puct
  window_start: 1
  window_step: 2
  window_max: 2
  batch_size: 96
  epochs: 2
  learning_rate: 0.05
  momentum: 0.9
  weight_decay: 0.0001
  value_weight: 2.0
  policy_weight: 1.0
  augment: true
  train_threads: 1
  network:
    encoding: spatial
    channels: 32
    blocks: 6
    pooling_every: 3
    pooled_channels: 16
    head_channels: 16
    downsample: 0
    value_scale: 30.0
    value_per_budget: true
    reward: gain
    summary: false
    prior_planes: false
    window: 0
  episode:
    prior_perturbation: 0.2
    field_alpha: 2.5
    random_start: true
    problem_start: 0.0
    max_steps: 200
    temperature: 0.5
    teacher: none
    teacher_share: 0.0
    empty_roi: search
    mix:
      cells:
      - 15
      - 15
      square: 0.5
      budget_exponent: 1.4
      budget_spread: 1.5
      budget_s:
      - 150.0
      - 150.0
      variance:
      - 0.01
      - 2.0
      lengthscale_fraction:
      - 0.08
      - 0.67
      mean:
      - 0.4
      - 0.6
      field_alpha:
      - 2.0
      - 3.5
      edge_start: 0.5
  altitudes_m:
  - 10.0
  - 14.0
  init_model: planning/alphazero/models/default.pt
