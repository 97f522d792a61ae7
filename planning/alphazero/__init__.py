"""The learned planner (paper §IV): PUCT tree search guided by a policy-value CNN, trained by self-play.

Modules: :mod:`~planning.alphazero.network` (the CNN), :mod:`~planning.alphazero.features` (its input planes),
:mod:`~planning.alphazero.inference` (torch / TorchScript / ONNX Runtime evaluators),
:mod:`~planning.alphazero.search` (PUCT), :mod:`~planning.alphazero.selfplay` (episodes, the worker function),
:mod:`~planning.alphazero.train` (schedules, replay window, network update), :mod:`~planning.alphazero.model`
(model files), :mod:`~planning.alphazero.planner` (the ``alphazero`` planner).
"""
