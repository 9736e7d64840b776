"""scalablemap.model: the ScalableMap network in plain PyTorch (its modules and contracts: docs/architecture.md,
section "Model"; presets and training: docs/training.md)."""

from scalablemap._extras import MissingDependency

try:
    import torch  # noqa: F401  (checked here so the error names the extra)
except ModuleNotFoundError as e:
    raise MissingDependency("torch", "scalablemap.model (the network)", "model") from e

from scalablemap.model.config import PRESETS, ModelConfig, get_preset

__all__ = ["ModelConfig", "PRESETS", "get_preset"]
