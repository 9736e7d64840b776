"""`map build --engine ray`: the same build on Ray Data, partitioned by tile and stitched across tile borders.

Stages (the functions are the local build's own, so the result is the same map):
1. Ray tasks read and decode the label files into frames (`scalablemap.maps.frames`); the driver keeps each
   frame's poses and elements (a few kB a frame), never a label file or a grid, and aligns the drives.
2. Ray tasks turn each frame into its contributions to the tiled grids: per tile whose halo'd block a cell
   falls in (its own and, near a border, a neighbour's), the cells and the quantised values of each layer.
3. A group-by on the tile adds up each tile's block (quantised weights: exact sums in any order, the same numbers
   as the local grid) and traces the tile's centre-line pieces (`build.block_pieces`), in parallel.
4. The driver stitches the pieces in the local build's order, fuses crossings and associates observations.
The grids are only ever held one tile at a time per worker, so memory grows with the area a worker handles.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
from collections.abc import Sequence

import numpy as np

from scalablemap._extras import require
from scalablemap.maps import extract
from scalablemap.maps.build import Block, BuildOptions, Piece, build_elements_from_pieces
from scalablemap.maps.faults import fault_point
from scalablemap.maps.frames import Frame
from scalablemap.maps.grid import GRID_CATEGORIES, TILE, frame_cells, quantize, range_weight, window_cells

LAYERS = ("view", "view_w") + tuple(f"{k}:{c}" for c in GRID_CATEGORIES for k in ("obs", "ev"))


def _tiles_of(cells: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """tile -> mask of the cells inside that tile's halo'd block."""
    h = extract.HALO
    out = {}
    lo = np.floor_divide(cells - h, TILE)
    hi = np.floor_divide(cells + h, TILE)
    for ti in range(int(lo[:, 0].min()), int(hi[:, 0].max()) + 1):
        for tj in range(int(lo[:, 1].min()), int(hi[:, 1].max()) + 1):
            i0, j0 = ti * TILE - h, tj * TILE - h
            m = (cells[:, 0] >= i0) & (cells[:, 0] < i0 + TILE + 2 * h)
            m &= (cells[:, 1] >= j0) & (cells[:, 1] < j0 + TILE + 2 * h)
            if m.any():
                out[(ti, tj)] = m
    return out


def frame_contributions(frame: Frame) -> list[dict]:
    """One frame's additions to every block they touch: rows {tile_i, tile_j, layer, ci, cj, v}."""
    cells, x_ego = window_cells(frame)
    parts = [("view", cells, np.ones(len(cells))), ("view_w", cells, quantize(range_weight(x_ego)))]
    for cat in GRID_CATEGORIES:
        c, w = frame_cells(frame, cat)
        parts += [(f"obs:{cat}", c, np.ones(len(c))), (f"ev:{cat}", c, quantize(w))]
    rows = []
    h = extract.HALO
    for layer, c, v in parts:
        if len(c) == 0:
            continue
        for (ti, tj), m in _tiles_of(c).items():
            local = c[m] - [ti * TILE - h, tj * TILE - h]
            rows.append(
                {
                    "tile_i": ti,
                    "tile_j": tj,
                    "layer": layer,
                    "ci": local[:, 0].astype(np.int32),
                    "cj": local[:, 1].astype(np.int32),
                    "v": v[m].astype(np.float32),
                }
            )
    return rows


def reduce_tile(rows, opt: BuildOptions) -> list[dict]:
    """All contributions to one tile -> its centre-line pieces (as rows)."""
    fault_point("ray-tile")
    ti, tj = int(rows["tile_i"][0]), int(rows["tile_j"][0])
    h = extract.HALO
    n = TILE + 2 * h
    layers = {k: np.zeros((n, n), np.float32) for k in LAYERS}
    for layer, ci, cj, v in zip(rows["layer"], rows["ci"], rows["cj"], rows["v"]):
        np.add.at(layers[str(layer)], (np.asarray(ci), np.asarray(cj)), np.asarray(v, dtype=np.float32))
    core_has_data = bool(layers["view"][h : h + TILE, h : h + TILE].any())
    out = []
    if not core_has_data:  # the local grid has no such tile
        return out
    from scalablemap.maps.build import tile_pieces_of_block

    blocks = {c: Block((ti, tj), ti * TILE - h, tj * TILE - h, n, layers) for c in GRID_CATEGORIES}
    for k, p in enumerate(tile_pieces_of_block(blocks, opt)):
        out.append({"category": p.category, "tile_i": ti, "tile_j": tj, "k": k, "points": p.points, "stats": p.stats})
    return out


@contextlib.contextmanager
def _ray():
    """A Ray connection: $RAY_ADDRESS when set, else a local cluster that is stopped again afterwards."""
    import ray
    import ray.data

    logging.getLogger("ray.data").setLevel(logging.WARNING)  # its plans and progress lines go to its log file
    ray.data.DataContext.get_current().enable_progress_bars = False
    own = not ray.is_initialized()
    if own:
        local = {} if os.environ.get("RAY_ADDRESS") else {"include_dashboard": False}
        try:
            ray.init(logging_level=logging.WARNING, **local)
        except Exception as e:  # Ray raises a bare Exception when its node cannot start
            from scalablemap.maps.frames import MapInputError

            raise MapInputError("--engine ray", f"Ray did not start ({e}); the local engine needs no cluster") from None
    try:
        yield ray
    finally:
        if own:
            ray.shutdown()


def _reader(info, manifest):
    from scalablemap.maps.frames import read_frame_file

    def read(batch) -> dict:
        fault_point("ray-read")
        out = [read_frame_file(pickle.loads(j), info, manifest) for j in batch["job"]]
        return {
            "i": np.asarray(batch["i"]),
            "result": np.array([pickle.dumps(o) for o in out], dtype=object),  # bytes: Arrow stores them as is
        }

    return read


def _pieces_from_rows(rows: Sequence[dict]) -> list[Piece]:
    order = sorted(rows, key=lambda r: (r["tile_i"], r["tile_j"], r["k"]))  # the local build's order
    return [Piece(r["category"], np.asarray(r["points"]), np.asarray(r["stats"])) for r in order]


def build_map_ray(label_dirs, *, manifest=None, origin=None, options: BuildOptions | None = None):
    """`build_map` on Ray Data (same arguments, same result)."""
    require("ray", extra="ray", what="scalablemap map build --engine ray")
    from scalablemap.maps.frames import finish_frames, label_jobs, read_manifest_info
    from scalablemap.maps.pipeline import assemble, to_document, with_skipped

    opt = options or BuildOptions()
    jobs, passed = label_jobs(label_dirs)
    info = read_manifest_info(manifest) if manifest is not None else None
    with _ray() as ray:
        ds = ray.data.from_items([{"i": k, "job": pickle.dumps(j)} for k, j in enumerate(jobs)])
        rows = sorted(ds.map_batches(_reader(info, manifest), batch_size=16).iter_rows(), key=lambda r: r["i"])
        frames, skipped = finish_frames([pickle.loads(r["result"]) for r in rows], manifest, info or ())
        fault_point("align")
        frames, doc_origin, summary = assemble(frames, origin, manifest, opt)
        items = [{"frame": pickle.dumps(f)} for f in frames]
        rows = ray.data.from_items(items).flat_map(lambda r: frame_contributions(pickle.loads(r["frame"])))
        pieces = rows.groupby(["tile_i", "tile_j"]).map_groups(
            lambda g: _as_batch(reduce_tile(g, opt)), batch_format="numpy"
        )
        piece_rows = list(pieces.iter_rows())
    elements = build_elements_from_pieces(frames, _pieces_from_rows(piece_rows), opt)
    doc = to_document(elements, frames, doc_origin, summary, label_dirs, manifest, opt, engine="ray")
    return with_skipped(doc, passed + skipped), frames


def _as_batch(rows: list[dict]) -> dict:
    keys = ("category", "tile_i", "tile_j", "k", "points", "stats")
    return {k: np.array([r[k] for r in rows], dtype=object) for k in keys}
