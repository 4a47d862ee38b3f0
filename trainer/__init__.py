"""Offline trainer: vectorized fleet simulator, MARL-CC and baselines, experiments, ONNX export."""

from marlcc.trainer import torch_ops as _torch_ops  # noqa: F401  (registers torch with shared.xp)
