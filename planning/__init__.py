"""Pure planning core: the planning problem, planners, and the evaluation harness.

- :mod:`planning.problem`: lattice, flight-time cost, budget, state, reward, presets;
- :mod:`planning.config`: validated config records from mappings (YAML), reused by the service config;
- :mod:`planning.planner`: the one planner interface and the lazy registry (:func:`make_planner`);
- :mod:`planning.prediction`: covariance predicted along a path in low-rank form;
- :mod:`planning.baselines`: random, lawnmower, greedy, CMA-ES, MCTS;
- :mod:`planning.evaluation`: simulated missions, paired comparisons, read-outs; :mod:`planning.figures`: plots;
- :mod:`planning.alphazero`: the learned planner.
"""
