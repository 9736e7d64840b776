"""scalablemap.model: the ScalableMap network in plain PyTorch (see model/README in docs)."""

from scalablemap._extras import require

require("torch", extra="model", what="scalablemap.model (the network)")

from scalablemap.model.config import ModelConfig, PRESETS, get_preset

__all__ = ["ModelConfig", "PRESETS", "get_preset"]
