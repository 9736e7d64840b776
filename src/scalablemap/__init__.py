"""ScalableMap Serve: vectorized HD-map inference from six surround-view cameras.

Every user-facing coordinate is in the nuScenes vehicle (ego) frame: x forward, y left, z up, metres,
origin at the centre of the rear axle projected onto the ground.

Subpackages:
    scalablemap.model       the network, presets, targets, losses, matching, post-processing (needs torch)
    scalablemap.service     the FastAPI inference service (needs the `serve` extra)
    scalablemap.client      typed HTTP client, labeling pipeline, rendering (base install only)
    scalablemap.data        dataset manifest, synthetic scenes, nuScenes conversion
    scalablemap.evaluation  chamfer-distance AP (MapTR protocol); numpy only
    scalablemap.training    the training loop
"""

__version__ = "0.1.0"

from scalablemap.geometry import CAMERA_ORDER, CLASSES, EGO_FRAME

__all__ = ["CAMERA_ORDER", "CLASSES", "EGO_FRAME", "__version__"]
