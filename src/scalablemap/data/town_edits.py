"""Edited towns (`synth --town SEED --town-edits SEED2`): the same town with at least 20 element-level edits.

Map frame: x east, y north, metres. An edit changes one truth element of the plan (town.py) and nothing else:
- removed: a crossing at an intersection arm (its slot stays, so no divider changes), a divider piece;
- added: a crossing at an arm that had none, a divider piece (a worn-off lane divider repainted, or a centre
  line on an unmarked street);
- moved: a divider piece shifted sideways by 2.0-2.6 m, or a kerb moved out by a lane width (3.0-3.6 m) along
  the middle of a street (tapered over 15 m at both ends; the boundary ring on that side moves there).
Edits keep at least `MIN_SPACING` metres between each other and are drawn from SEED2 so they spread over the
whole town. Element ids stay those of the prior for every element that was not edited.
"""

from __future__ import annotations

import copy
import math

import numpy as np
from shapely.geometry import Point

from scalablemap.data.synth import YELLOW, Marking, Stripe
from scalablemap.data.town import Plan, divider_pieces, realise

MIN_SPACING = 45.0
TARGETS = {"remove_crossing": 5, "add_crossing": 5, "remove_divider": 4, "add_divider": 4, "shift_divider": 4,
           "move_kerb": 4}  # fmt: skip


def _centre(geom) -> np.ndarray:
    c = geom.centroid
    return np.array([c.x, c.y])


def _candidates(plan: Plan, prior) -> dict[str, list]:
    """Per kind: (location (x, y), action) where action(plan) applies the edit to a plan and returns its record."""
    by_id = {e.element_id: e for e in prior.elements}
    rings = prior.by_category("boundary")
    out: dict[str, list] = {k: [] for k in TARGETS}
    for k, sl in enumerate(plan.slots):
        eid = f"crossing-n{sl.node:03d}-e{sl.street:03d}"
        s = plan.streets[sl.street]
        loc = s.road.center[(sl.i0 + sl.i1) // 2]
        if sl.painted and eid in by_id and s.b is not None:
            out["remove_crossing"].append((loc, ("remove_crossing", k, eid)))
        elif not sl.painted and s.b is not None:
            out["add_crossing"].append((loc, ("add_crossing", k, eid)))
    for s in plan.streets:
        if s.b is None:
            continue
        for mi, m in enumerate(s.road.markings):
            for p, i0, i1 in divider_pieces(s):
                eid = f"divider-e{s.sid:03d}-m{mi}-p{p}"
                loc = s.road.center[(i0 + i1) // 2]
                if eid in s.removed and i1 - i0 > 15:
                    out["add_divider"].append((loc, ("repaint", s.sid, eid)))
                elif eid in by_id and by_id[eid].geom.length > 20:
                    out["remove_divider"].append((loc, ("remove_divider", s.sid, eid)))
                    shift = _room_for_shift(s, m)
                    if shift is not None:
                        out["shift_divider"].append((loc, ("shift_divider", s.sid, eid, shift)))
        if s.road.median == "none" and s.free[1] - s.free[0] > 30:
            out["add_divider"].append((s.road.center[len(s.road.center) // 2], ("centre_line", s.sid)))
        if not s.mid and s.free[1] - s.free[0] > 90:
            i = (s.free[0] + s.free[1]) // 2
            for side in (-1, 1):
                edge = s.road.left_edge if side > 0 else s.road.right_edge
                kerb = Point(s.road.center[i] + (edge + side * 0.5) * s.road.normals[i])
                ring = min(rings, key=lambda e: e.geom.distance(kerb)).element_id
                out["move_kerb"].append((np.array([kerb.x, kerb.y]), ("move_kerb", s.sid, side, ring)))
    return out


def _room_for_shift(s, m: Marking) -> float | None:
    """A lateral shift of 2.0-2.6 m that keeps the divider 1 m from the kerbs, the other dividers and the island."""
    others = [o.offset for o in s.road.markings if o is not m]
    for mag in (2.3, 2.0, 2.6):
        for sign in (1, -1):
            d = m.offset + sign * mag
            if not s.road.right_edge + 1.0 <= d <= s.road.left_edge - 1.0:
                continue
            if any(abs(d - o) < 1.0 for o in others):
                continue
            if s.road.median == "island" and abs(d) < s.road.half_median + 0.5:
                continue
            return sign * mag
    return None


def _apply(plan: Plan, action, rng) -> dict:
    kind = action[0]
    if kind in ("remove_crossing", "add_crossing"):
        sl = plan.slots[action[1]]
        sl.painted = kind == "add_crossing"
        what = "removed" if kind == "remove_crossing" else "added"
        return {"change": what, "category": "ped_crossing", "element_id": action[2],
                "description": f"crossing on street e{sl.street:03d} at intersection n{sl.node:03d} {what}"}  # fmt: skip
    s = plan.streets[action[1]]
    if kind == "remove_divider":
        s.removed.add(action[2])
        return {"change": "removed", "category": "divider", "element_id": action[2],
                "description": f"divider {action[2]} of street e{s.sid:03d} removed (paint gone)"}  # fmt: skip
    if kind == "repaint":
        s.removed.discard(action[2])
        return {"change": "added", "category": "divider", "element_id": action[2],
                "description": f"lane divider {action[2]} of street e{s.sid:03d} painted where there was none"}  # fmt: skip
    if kind == "centre_line":
        dash = (3.0, 6.0)
        s.road.markings.append(Marking(0.0, "road_divider", [Stripe(0.0, 0.15, YELLOW, dash, 0.0)]))
        mi = len(s.road.markings) - 1
        eid = f"divider-e{s.sid:03d}-m{mi}-p0"
        return {"change": "added", "category": "divider", "element_id": eid, "all_pieces": (s.sid, mi),
                "description": f"dashed yellow centre line painted on unmarked street e{s.sid:03d}"}  # fmt: skip
    if kind == "shift_divider":
        s.shifted[action[2]] = action[3]
        return {"change": "moved", "category": "divider", "element_id": action[2], "distance_m": abs(action[3]),
                "description": f"divider {action[2]} repainted {abs(action[3]):.1f} m to the "
                f"{'left' if action[3] > 0 else 'right'} of street e{s.sid:03d}'s direction"}  # fmt: skip
    side = action[2]
    widths = (s.road.left_widths if side > 0 else s.road.right_widths) or s.road.left_widths + s.road.right_widths
    extra = round(float(np.clip(np.mean(widths) + rng.normal(0, 0.1), 3.0, 3.6)), 2)  # a lane width
    s.kerb_extra[side] = extra
    return {"change": "moved", "category": "boundary", "street": s.sid, "side": side, "distance_m": extra,
            "description": f"kerb on the {'left' if side > 0 else 'right'} of street e{s.sid:03d} moved out by "
            f"{extra:.2f} m (a lane width) along the middle of the street"}  # fmt: skip


def _choose(plan: Plan, prior, rng) -> list[dict]:
    """Apply edits to `plan` (in place), round robin over the kinds, each at least MIN_SPACING from the others."""
    cands = _candidates(plan, prior)
    pools = {k: [cands[k][int(i)] for i in rng.permutation(len(cands[k]))] for k in TARGETS}
    counts = dict.fromkeys(TARGETS, 0)
    locs, records, progress, rings = [], [], True, set()
    while progress:
        progress = False
        for kind, target in TARGETS.items():
            while counts[kind] < target and pools[kind]:
                loc, action = pools[kind].pop()
                if action[0] == "move_kerb" and action[3] in rings:
                    continue  # one kerb move per boundary element
                if all(math.dist(loc, c) >= MIN_SPACING for c in locs):
                    if action[0] == "move_kerb":
                        rings.add(action[3])
                    records.append(_apply(plan, action, rng))
                    locs.append(loc)
                    counts[kind] += 1
                    progress = True
                    break
    return records


def _longest(geom):
    parts = [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "LineString" and not g.is_empty]
    return max(parts, key=lambda g: g.length) if parts else None


def _kerb_ring(plan: Plan, town, rec):
    s = plan.streets[rec["street"]]
    i = (s.free[0] + s.free[1]) // 2
    edge = s.road.left_edge if rec["side"] > 0 else s.road.right_edge
    p = s.road.center[i] + (edge + rec["side"] * rec["distance_m"]) * s.road.normals[i]
    rings = town.by_category("boundary")
    return min(rings, key=lambda e: e.geom.distance(Point(p)))


def edit_town(plan: Plan, edits_seed: int):
    """(edited Town, changes): the town of `plan` with edits drawn from `edits_seed`; `plan` is left unchanged.

    changes: [{"change", "category", "element_id", "description", "geom" (now, or as it was when removed),
    "prior_geom" (moved), "moved_part" (moved: the stretch now >= 1 m from where it was), "distance_m"}].
    """
    prior = realise(plan)
    edited = copy.deepcopy(plan)
    rng = np.random.default_rng([int(edits_seed), 8, int(plan.seed)])
    records = _choose(edited, prior, rng)
    town = realise(edited)
    before = {e.element_id: e for e in prior.elements}
    now = {e.element_id: e for e in town.elements}
    changes = []
    for rec in records:
        if "all_pieces" in rec:
            sid, mi = rec.pop("all_pieces")
            ids = [k for k in now if k.startswith(f"divider-e{sid:03d}-m{mi}-")]
            changes += [{**rec, "element_id": k, "geom": now[k].geom} for k in ids]
            continue
        if rec["category"] == "boundary":
            ring = _kerb_ring(edited, town, rec)
            rec["element_id"] = ring.element_id
            old = before[ring.element_id].geom
            rec.update(geom=ring.geom, prior_geom=old, moved_part=_longest(ring.geom.difference(old.buffer(1.0))))
            rec.pop("street"), rec.pop("side")
        elif rec["change"] == "removed":
            rec["geom"] = before[rec["element_id"]].geom
        elif rec["change"] == "added":
            if rec["element_id"] not in now:
                continue  # clipped away at the town's edge
            rec["geom"] = now[rec["element_id"]].geom
        else:
            rec.update(geom=now[rec["element_id"]].geom, prior_geom=before[rec["element_id"]].geom)
            rec["moved_part"] = rec["geom"]
        changes.append(rec)
    return town, changes


def changes_document(changes: list[dict], origin, town_obj: dict) -> dict:
    """The edits as an RFC 7946 FeatureCollection (profile scalablemap-changes/1)."""
    from scalablemap.data.town_io import geometry_pair, georef_for
    from scalablemap.formats.mapworld import CHANGES_PROFILE, map_frame_member

    georef = georef_for(origin)
    feats, seen = [], {}
    for c in changes:
        fid = f"{c['change']}:{c['element_id']}"
        seen[fid] = seen.get(fid, 0) + 1
        fid += "" if seen[fid] == 1 else f"#{seen[fid]}"  # two edits of one element: ids stay unique in the file
        geo, mp = geometry_pair(c["geom"], georef)
        props = {"change": c["change"], "category": c["category"], "element_id": c["element_id"],
                 "distance_m": c.get("distance_m"), "description": c["description"]}  # fmt: skip
        f = {"type": "Feature", "id": fid, "geometry": geo, "properties": props,
             "map_geometry": mp}  # fmt: skip
        if c["change"] == "moved":
            f["prior_map_geometry"] = geometry_pair(c["prior_geom"], georef)[1]
            if c.get("moved_part") is not None:
                f["moved_part_map_geometry"] = geometry_pair(c["moved_part"], georef)[1]
        feats.append(f)
    return {"type": "FeatureCollection", "profile": CHANGES_PROFILE, "map_frame": map_frame_member(origin),
            "town": town_obj, "features": feats}  # fmt: skip


def edit_spread(changes: list[dict], bounds) -> dict:
    """How the edits spread: {"count", "kinds", "quadrants" (edits per quarter of the town)}."""
    xmin, ymin, xmax, ymax = bounds
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    quads = [0, 0, 0, 0]
    for c in changes:
        p = c["geom"].centroid if c.get("moved_part") is None else c["moved_part"].centroid
        quads[(p.x >= cx) + 2 * (p.y >= cy)] += 1
    kinds = {}
    for c in changes:
        kinds[c["change"]] = kinds.get(c["change"], 0) + 1
    return {"count": len(changes), "kinds": kinds, "quadrants": quads}


__all__ = ["MIN_SPACING", "changes_document", "edit_spread", "edit_town"]
