"""Predicted map elements -> a FeatureCollection in the ego frame (our documented GeoJSON profile).

The encoder is `scalablemap.formats.geojson` (the one owner of the profile); this module keeps the service's
names `feature_collection` and `dumps`. The profile is described there.

The service appends a `timing` member last (queue, inference, total ms, ...) unless the request says
`timing=false`; everything before it is byte-identical for identical requests, and with `timing=false` the
whole body is. The same timings are in the `Server-Timing` and `X-Timing` headers.
"""

from __future__ import annotations

from scalablemap.formats.geojson import GEOJSON_PROFILE, dumps, feature_collection

__all__ = ["GEOJSON_PROFILE", "dumps", "feature_collection"]
