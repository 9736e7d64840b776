"""The predictor seam: everything the service asks of a model, as a `typing.Protocol`.

Two implementations satisfy it structurally (neither imports this module): `scalablemap.model.inference.Predictor`
(the real model) and `scalablemap.service.testing.FakePredictor` (torch-free, for tests and benchmarks). Every
member is required, so the service calls them directly instead of probing for capabilities; a predictor without a
per-camera fast path returns a `CollectingBuilder` from `begin_prepare`, one without warm-up images returns None
from `warmup_images`. `tests/test_predictor_protocol.py` checks both implementations against it, signatures
included. Coordinates of the elements `run` returns are in the nuScenes ego frame (x forward, y left, metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from scalablemap.geometry import CAMERA_ORDER

if TYPE_CHECKING:
    import numpy as np

    from scalablemap.model.config import ModelConfig
    from scalablemap.schema import Calibration


@runtime_checkable
class InputBuilder(Protocol):
    """One sample's network input, filled camera by camera (from the decode threads), then finished."""

    def add(self, i: int, image: Any, source_size: tuple[int, int] | None = None) -> None:
        """Camera `i` (CAMERA_ORDER) decoded: `image` uint8 (H, W, 3); `source_size` (W, H) the intrinsics refer to."""

    def finish(self, calibration: Calibration) -> Any:
        """The prepared sample (what `Predictor.run` takes), once all six cameras are in."""


@runtime_checkable
class Predictor(Protocol):
    """What the service needs from a model (see the module docstring)."""

    cfg: ModelConfig
    """The model's config: `image_size` (decode target), `to_json()` (the config hash), ranges, classes."""
    batch_mode: str
    """"batched" (one forward per batch) or "sequential" (batch-1 forwards): picks the batcher's wait."""
    inline_finish: bool
    """True when `begin_prepare().finish` is cheap enough for the event loop, False to run it in a decode thread."""
    streams: int
    """How many calls of `run` may execute at once (the batcher's workers): 1 unless the predictor allows more."""

    def prepare(
        self,
        images: Sequence[Any],
        calibration: Calibration,
        source_sizes: Sequence[tuple[int, int] | None] | None = None,
    ) -> Any:
        """Six images (CAMERA_ORDER) and their calibration -> one prepared sample."""

    def begin_prepare(self) -> InputBuilder:
        """A fresh per-camera input builder for one request."""

    def run(self, prepared: Sequence[Any], score_threshold: Any = None, max_elements: Any = None) -> list[list[dict]]:
        """A batch of prepared samples -> per sample, elements {"category", "score", "points" (P, 2) ego metres,
        "closed", "query_id"}, best first; thresholds and caps are None, one value, or one value per sample."""

    def warmup(self, max_batch_size: int = 1) -> Sequence[int]:
        """Run every batch size the service will use once; returns those sizes."""

    def warmup_images(self) -> list[np.ndarray] | None:
        """Six images to warm the decode threads' preprocessing with, or None when there is nothing to warm."""

    def info(self) -> dict[str, Any]:
        """What GET /v1/model reports: preset, checkpoint_sha256, weights, device, batch_mode, ranges, ..."""


class CollectingBuilder:
    """The input builder of a predictor without a per-camera fast path: keeps the decoded images and calls
    `predictor.prepare` once all six are in (`finish`, which such a predictor runs in a decode thread)."""

    def __init__(self, predictor: Predictor):
        self.predictor = predictor
        self.images: list = [None] * len(CAMERA_ORDER)
        self.sizes: list = [None] * len(CAMERA_ORDER)

    def add(self, i: int, image: Any, source_size: tuple[int, int] | None = None) -> None:
        self.images[i] = image
        self.sizes[i] = source_size

    def finish(self, calibration: Calibration) -> Any:
        return self.predictor.prepare(self.images, calibration, self.sizes)


def missing_members(obj: Any) -> list[str]:
    """The Predictor members `obj` lacks (empty when it satisfies the protocol)."""
    names = list(Predictor.__annotations__) + [
        n for n, v in vars(Predictor).items() if callable(v) and not n.startswith("_")
    ]
    present = set(dir(obj))
    return [n for n in dict.fromkeys(names) if n not in present]


__all__ = ["CollectingBuilder", "InputBuilder", "Predictor", "missing_members"]
