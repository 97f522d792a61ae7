"""Baseline planners (paper §V-C, DESIGN §4): random, lawnmower, greedy, CMA-ES, MCTS.

Get them by name through :func:`planning.planner.make_planner`.
"""
