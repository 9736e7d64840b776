"""The project's wire formats, one owner each (torch-free, no web framework).

- `scalablemap.formats.manifest`: `manifest.jsonl` (one `scalablemap.schema.ManifestSample` per line): read,
  validate, write; one error type, `ManifestError`, that names the file, the line and the field.
- `scalablemap.formats.geojson`: the service's GeoJSON profile (`scalablemap-ego/1`): encode predicted elements
  to a FeatureCollection in the ego frame (plus the optional global-frame members from an ego pose) and decode
  one back to elements, with errors that name the field.
- `scalablemap.formats.mapworld`: the map world's files (a town truth, a built map, a change set, truth poses):
  their profiles, the `map_frame` member, the written decimals, the truth poses' rotation, the frame window of a
  label file and the matching distances the files record. `scalablemap.data` writes towns with them and
  `scalablemap.maps` reads and writes maps with them.
- `scalablemap.formats.problem`: the RFC 9457 problem+json error body (`{type, title, status, detail, instance,
  request_id, errors: [{field, message}]}`): build it (the service, the stand-in server), read it (the client).

Every other module calls these; a change of a format is an edit here. Coordinates are in the nuScenes ego frame
(x forward, y left, z up, metres, origin at the rear axle on the ground).
"""
