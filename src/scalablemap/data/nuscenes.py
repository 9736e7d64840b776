"""`scalablemap convert-nuscenes`: nuScenes tables + map expansion -> a manifest dataset (ego-frame GT).

The devkit is not needed: the JSON tables (`sample`, `sample_data`, `calibrated_sensor`, `sensor`, `ego_pose`,
`scene`, `log`) and the map-expansion files (`maps/expansion/<location>.json`) are
read directly. Ground truth follows the MapTR rules (OD-15) in OUR frame (OD-01): the patch is
centred on the ego, rotated by the ego yaw, x_range x y_range of the nuScenes ego frame (x forward, y left,
z up, metres, origin at the rear axle on the ground). The reference ego pose of a sample is that of its
LIDAR_TOP key frame (CAM_FRONT when there is no lidar); each camera's sensor2ego is expressed relative to that
pose through the global frame (camera -> ego(t_cam) -> global -> ego(t_ref)), as the official pipeline does
(OD-04).
Images are referenced in place (paths relative to the output folder).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from pathlib import Path

import numpy as np
from PIL import Image
from shapely import affinity
from shapely.geometry import LineString, Polygon, box
from shapely.strtree import STRtree

from scalablemap.console import error_line
from scalablemap.data.gt import extract_vectors, rasterize_polygons_png
from scalablemap.data.manifest import RANGES, sample_to_json, write_dataset_info
from scalablemap.geometry import CAMERA_ORDER, pose_matrix, quat_to_rot, rot_to_quat

log = logging.getLogger("scalablemap.nuscenes")

MINI_SPLITS = {
    "train": [
        "scene-0061",
        "scene-0553",
        "scene-0655",
        "scene-0757",
        "scene-0796",
        "scene-1077",
        "scene-1094",
        "scene-1100",
    ],
    "val": ["scene-0103", "scene-0916"],
}
MAP_LAYERS = ("road_divider", "lane_divider", "ped_crossing", "road_segment", "lane", "drivable_area")


class NuScenesFormatError(ValueError):
    """A missing or malformed nuScenes table / map file; the message names the file and the record."""


def _load_table(root: Path, name: str) -> list[dict]:
    path = root / f"{name}.json"
    if not path.is_file():
        raise NuScenesFormatError(f"{path}: table not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise NuScenesFormatError(f"{path}: invalid JSON at line {e.lineno} ({e.msg})") from None
    if not isinstance(data, list):
        raise NuScenesFormatError(f"{path}: expected a JSON list of records")
    return data


def _field(rec: dict, key: str, where: str):
    try:
        return rec[key]
    except (KeyError, TypeError):
        raise NuScenesFormatError(
            f"{where}: record {rec.get('token', '?') if isinstance(rec, dict) else rec!r} has no field {key!r}"
        ) from None


def split_scenes(version: str, split: str) -> list[str]:
    """Scene names of a split: the official mini lists, or nuscenes.utils.splits for trainval (needs the devkit)."""
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    if version == "v1.0-mini":
        return list(MINI_SPLITS[split])
    if version == "v1.0-trainval":
        try:
            from nuscenes.utils.splits import create_splits_scenes
        except ImportError:
            raise RuntimeError(
                "the v1.0-trainval scene split lists come from the nuScenes devkit, which is not installed; "
                "install it with pip install 'scalablemap-serve[nuscenes]' (or pip install nuscenes-devkit)"
            ) from None
        return list(create_splits_scenes()[split])
    raise ValueError(f"unsupported version {version!r}; use v1.0-mini or v1.0-trainval")


# ---------------------------------------------------------------- map expansion


class MapExpansion:
    """One map-expansion JSON: shapely geometry per layer (global frame) with an STR tree for patch queries."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise NuScenesFormatError(f"{self.path}: map-expansion file not found")
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise NuScenesFormatError(f"{self.path}: invalid JSON at line {e.lineno} ({e.msg})") from None
        for key in ("node", "line", "polygon", *MAP_LAYERS):
            if key not in data:
                raise NuScenesFormatError(f"{self.path}: missing layer {key!r}")
        where = str(self.path)
        self.nodes = {
            _field(n, "token", where): (float(_field(n, "x", where)), float(_field(n, "y", where)))
            for n in data["node"]
        }
        self._lines = {_field(rec, "token", where): rec for rec in data["line"]}
        self._polys = {_field(rec, "token", where): rec for rec in data["polygon"]}
        self.layers: dict[str, list] = {}
        for layer in ("road_divider", "lane_divider"):
            self.layers[layer] = [
                g
                for g in (self._line(_field(r, "line_token", f"{where} {layer}")) for r in data[layer])
                if g is not None
            ]
        for layer in ("ped_crossing", "road_segment", "lane"):
            self.layers[layer] = [
                g
                for g in (self._polygon(_field(r, "polygon_token", f"{where} {layer}")) for r in data[layer])
                if g is not None
            ]
        self.layers["drivable_area"] = [
            g
            for r in data["drivable_area"]
            for t in _field(r, "polygon_tokens", f"{where} drivable_area")
            if (g := self._polygon(t)) is not None
        ]
        self.trees = {k: STRtree(v) if v else None for k, v in self.layers.items()}

    def _xy(self, token: str):
        try:
            return self.nodes[token]
        except KeyError:
            raise NuScenesFormatError(f"{self.path}: unknown node token {token!r}") from None

    def _line(self, token: str):
        rec = self._lines.get(token)
        if rec is None:
            raise NuScenesFormatError(f"{self.path}: unknown line token {token!r}")
        pts = [self._xy(t) for t in rec.get("node_tokens", [])]
        return LineString(pts) if len(pts) >= 2 else None

    def _polygon(self, token: str):
        rec = self._polys.get(token)
        if rec is None:
            raise NuScenesFormatError(f"{self.path}: unknown polygon token {token!r}")
        ext = [self._xy(t) for t in rec.get("exterior_node_tokens", [])]
        if len(ext) < 3:
            return None
        holes = [[self._xy(t) for t in h.get("node_tokens", [])] for h in rec.get("holes", [])]
        return Polygon(ext, [h for h in holes if len(h) >= 3])

    def query(self, layer: str, patch) -> list:
        tree = self.trees[layer]
        if tree is None:
            return []
        return [self.layers[layer][i] for i in tree.query(patch)]


def _to_ego(geom, x: float, y: float, yaw: float):
    """Global -> ego: translate by (-x, -y), rotate by -yaw (an exact rigid transform of the 2-D geometry)."""
    c, s = math.cos(yaw), math.sin(yaw)
    # [x_e, y_e] = R(-yaw) [x_g - x, y_g - y]
    return affinity.affine_transform(geom, [c, s, -s, c, -(c * x + s * y), s * x - c * y])


def map_gt(nmap: MapExpansion, pose_xy_yaw, x_range, y_range, mask_resolution: float = 0.15):
    """GT vectors and drivable PNG (uint8 0/255) for an ego pose (x, y, yaw) in the global frame."""
    x, y, yaw = pose_xy_yaw
    ego_patch = box(x_range[0], y_range[0], x_range[1], y_range[1])
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array(ego_patch.exterior.coords)
    glob = Polygon(corners @ np.array([[c, s], [-s, c]]) + [x, y])  # patch in the global frame

    def ego_geoms(layer, polygons: bool):
        out = []
        for g in nmap.query(layer, glob):
            part = g.intersection(glob)
            if part.is_empty or (polygons and not part.is_valid):
                continue
            out.append(_to_ego(part, x, y, yaw))
        return out

    dividers = ego_geoms("road_divider", False) + ego_geoms("lane_divider", False)
    crossings = ego_geoms("ped_crossing", True)
    roads = ego_geoms("road_segment", True) + ego_geoms("lane", True)
    vectors = extract_vectors(dividers, crossings, roads, x_range, y_range)
    drivable = rasterize_polygons_png(
        [g.buffer(0) for g in ego_geoms("drivable_area", True)] or [], x_range, y_range, mask_resolution
    )
    return vectors, drivable


# ---------------------------------------------------------------- tables


def _yaw(q) -> float:
    R = quat_to_rot(q)
    return math.atan2(R[1, 0], R[0, 0])


class NuScenesTables:
    """The nuScenes tables needed for conversion, indexed by token."""

    def __init__(self, dataroot, version: str):
        self.dataroot = Path(dataroot)
        root = self.dataroot / version
        if not root.is_dir():
            raise NuScenesFormatError(f"{root}: version folder not found")
        idx = lambda name: {_field(r, "token", str(root / f"{name}.json")): r for r in _load_table(root, name)}  # noqa: E731
        self.sample = idx("sample")
        self.sample_data = idx("sample_data")
        self.calibrated_sensor = idx("calibrated_sensor")
        self.sensor = idx("sensor")
        self.ego_pose = idx("ego_pose")
        self.scene = idx("scene")
        self.log = idx("log")
        self.key_frames: dict[str, dict[str, dict]] = {}  # sample token -> channel -> sample_data
        for sd in self.sample_data.values():
            if not sd.get("is_key_frame", False):
                continue
            cs = self.calibrated_sensor[_field(sd, "calibrated_sensor_token", "sample_data")]
            channel = self.sensor[_field(cs, "sensor_token", "calibrated_sensor")]["channel"]
            self.key_frames.setdefault(sd["sample_token"], {})[channel] = sd

    def scene_samples(self, scene: dict) -> list[dict]:
        out, token = [], scene.get("first_sample_token")
        while token:
            s = self.sample[token]
            out.append(s)
            token = s.get("next") or None
        return out


def convert_sample(tables: NuScenesTables, sample: dict, nmap: MapExpansion, out: Path, x_range, y_range) -> dict:
    """One manifest record (dict) for a nuScenes sample; writes its drivable mask PNG under out/masks."""
    frames = tables.key_frames.get(sample["token"], {})
    missing = [c for c in CAMERA_ORDER if c not in frames]
    if missing:
        raise NuScenesFormatError(f"sample {sample['token']}: no key-frame image for {missing}")
    ref = frames.get("LIDAR_TOP") or frames["CAM_FRONT"]
    ref_pose = tables.ego_pose[ref["ego_pose_token"]]
    T_global_ref = pose_matrix(ref_pose["translation"], ref_pose["rotation"])
    T_ref_global = np.linalg.inv(T_global_ref)
    cameras, images = {}, {}
    for cam in CAMERA_ORDER:
        sd = frames[cam]
        cs = tables.calibrated_sensor[sd["calibrated_sensor_token"]]
        K = _field(cs, "camera_intrinsic", "calibrated_sensor")
        T_ego_cam = pose_matrix(cs["translation"], cs["rotation"])
        pose = tables.ego_pose.get(sd["ego_pose_token"])
        T = T_ego_cam if pose is None else T_ref_global @ pose_matrix(pose["translation"], pose["rotation"]) @ T_ego_cam
        cameras[cam] = {
            "intrinsics": K,
            "sensor2ego": {"translation": T[:3, 3].tolist(), "rotation": rot_to_quat(T[:3, :3]).tolist()},
        }
        images[cam] = os.path.relpath(tables.dataroot / sd["filename"], out)
    x, y = ref_pose["translation"][:2]
    vectors, drivable = map_gt(nmap, (float(x), float(y), _yaw(ref_pose["rotation"])), x_range, y_range)
    mask_rel = f"masks/{sample['token']}.png"
    Image.fromarray(drivable).save(out / mask_rel)
    scene = tables.scene[sample["scene_token"]]
    return {
        "sample_id": sample["token"],
        "images": images,
        "cameras": cameras,
        "ego_pose": {
            "translation": list(map(float, ref_pose["translation"])),
            "rotation": list(map(float, ref_pose["rotation"])),
        },
        "vectors": vectors,
        "drivable_mask": mask_rel,
        "meta": {
            "scene": scene["name"],
            "timestamp": sample.get("timestamp"),
            "location": tables.log[scene["log_token"]]["location"],
            "frame": "ego",
        },
    }


def convert(
    dataroot,
    version: str,
    split: str,
    out,
    range_name: str = "long",
    scenes: list[str] | None = None,
    skip_empty: bool = False,
) -> int:
    """Convert a split to a manifest dataset in `out`; returns the number of samples written."""
    out = Path(out)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    r = RANGES[range_name]
    tables = NuScenesTables(dataroot, version)
    wanted = set(scenes if scenes is not None else split_scenes(version, split))
    maps: dict[str, MapExpansion] = {}
    n = 0
    tmp = out / "manifest.jsonl.tmp"
    with tmp.open("w", encoding="utf-8") as f:
        for scene in sorted(tables.scene.values(), key=lambda s: s["name"]):
            if scene["name"] not in wanted:
                continue
            location = tables.log[scene["log_token"]]["location"]
            if location not in maps:  # lazily, by the scene's map location
                maps[location] = MapExpansion(Path(dataroot) / "maps" / "expansion" / f"{location}.json")
            for sample in tables.scene_samples(scene):
                rec = convert_sample(tables, sample, maps[location], out, r["x_range"], r["y_range"])
                if skip_empty and not rec["vectors"]:
                    continue
                f.write(sample_to_json(rec) + "\n")
                n += 1
    tmp.replace(out / "manifest.jsonl")
    write_dataset_info(
        out,
        r["x_range"],
        r["y_range"],
        range_name,
        "scalablemap.convert-nuscenes",
        version=version,
        split=split,
        dataroot=str(Path(dataroot).resolve()),
    )
    return n


def add_arguments(p) -> None:
    p.add_argument("--dataroot", required=True, type=Path, help="nuScenes root (holds v1.0-*/, samples/, maps/)")
    p.add_argument("--version", default="v1.0-mini", choices=["v1.0-mini", "v1.0-trainval"])
    p.add_argument("--split", default="train", choices=["train", "val"])
    p.add_argument("--out", required=True, type=Path, help="output dataset folder")
    p.add_argument(
        "--range", choices=sorted(RANGES), default="long", help="GT range: long (x +-60 m) or regular (+-30 m)"
    )
    p.add_argument("--skip-empty", action="store_true", help="drop samples without any GT element")
    p.add_argument(
        "--overwrite", action="store_true", help="replace the manifest and masks of a dataset already in --out"
    )


def check_args(args) -> str | None:
    """The first problem with the paths of a `convert-nuscenes` command line (naming the option), or None."""
    root = Path(args.dataroot)
    if not root.is_dir():
        return f"--dataroot {root}: no such folder (expected the nuScenes root holding {args.version}/ and maps/)"
    if not (root / args.version).is_dir():
        found = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir())
        have = f"it holds {', '.join(found)}" if found else "it holds no v1.0-* folder"
        return f"--dataroot {root}: no {args.version}/ tables folder ({have}); check --dataroot and --version"
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file, not a folder"
    if (out / "manifest.jsonl").is_file() and not args.overwrite:
        return f"--out {out} already holds a dataset (manifest.jsonl); write to a new folder or pass --overwrite"
    return None


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    problem = check_args(args)
    if problem is not None:
        log.error("%s", error_line("convert-nuscenes", problem))
        return 2
    if args.overwrite:
        from scalablemap.data.synth_target import clear_dataset

        clear_dataset(args.out)  # the old dataset's manifest and masks: none is left behind
    made = not Path(args.out).exists()
    try:
        n = convert(args.dataroot, args.version, args.split, args.out, args.range, skip_empty=args.skip_empty)
    except (NuScenesFormatError, RuntimeError, ValueError) as e:
        log.error("%s", error_line("convert-nuscenes", str(e)))
        if made and not any(p.is_file() for p in Path(args.out).rglob("*")):
            shutil.rmtree(args.out, ignore_errors=True)  # leave no empty output folder behind
        return 2
    log.info("wrote %d samples to %s (GT in the nuScenes ego frame: x forward, y left, z up, metres)", n, args.out)
    return 0


__all__ = [
    "MINI_SPLITS",
    "MapExpansion",
    "NuScenesFormatError",
    "NuScenesTables",
    "add_arguments",
    "convert",
    "convert_sample",
    "main",
    "map_gt",
    "split_scenes",
]
