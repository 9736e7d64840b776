"""ScalableMap Serve: vectorized HD-map inference from six surround-view cameras.

Every user-facing coordinate is in the nuScenes vehicle (ego) frame: x forward, y left, z up, metres,
origin at the centre of the rear axle projected onto the ground.

Folders and what they need (docs/architecture.md says the same):
    scalablemap (src/scalablemap/*.py)  the core: frames and geometry, schema, image decoding and its limits
                            (imaging), the label-folder rules (labelfolder), georeferencing (geo), pictures
                            (render), extras, the CLI; torch-free
    scalablemap.formats     the wire formats: manifest, GeoJSON (ego and WGS 84), problem+json; torch-free
    scalablemap.client      typed HTTP client, the HTTP labeler, rendering (client/); torch-free
    scalablemap.model       the network, presets, preprocessing, losses, post-processing (model/); needs torch
    scalablemap.service     the FastAPI inference service (service/); needs torch and FastAPI (`serve` extra)
    scalablemap.data        synthetic scenes, nuScenes conversion; torch-free but the training dataset
    scalablemap.evaluation  chamfer-distance AP (MapTR protocol); torch-free but `eval --checkpoint`
    scalablemap.maps        the map builder (label folders -> one map per area); torch-free
    scalablemap.training    the training loop; needs torch
    scalablemap.fleet       labeling on Ray Data (`label --engine ray`); needs torch and Ray
    scalablemap.bench       every benchmark (`scalablemap bench`; bench/gpu.sh is its GPU entry point); needs torch
"""

__version__ = "0.1.0"

from scalablemap.geometry import CAMERA_ORDER, CLASSES, EGO_FRAME

__all__ = ["CAMERA_ORDER", "CLASSES", "EGO_FRAME", "__version__"]
