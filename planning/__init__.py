"""Pure planning core: the planning problem, planners, and the evaluation harness."""
