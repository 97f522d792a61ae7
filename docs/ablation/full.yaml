# The full method; every other variant changes exactly one thing. Budget: see docs/ablation.md.
episodes: 48
workers: 1
