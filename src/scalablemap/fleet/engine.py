"""`scalablemap label --engine ray`: the driver. Reads the manifest, runs Ray Data, writes the labeler's layout.

    manifest lines (driver) -> from_items (a window of samples) -> map_batches(prepare_rows)   CPU tasks
        -> map_batches(PredictorStage | ServerStage, ActorPoolStrategy)                          model actors
        -> iter_batches (driver) -> <name>.geojson (atomic), index.jsonl, failures.jsonl

The output folder is the HTTP labeler's (`scalablemap.client.label`), written by the same helpers: one GeoJSON
per sample named `safe_name(sample_id)`, written atomically by the driver; `index.jsonl` appended per finished
sample; `failures.jsonl` rewritten per run; the folder lock. Either labeler resumes the other's folder. Every
coordinate is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the ground).

Exactly once. The driver is the only writer, and the file's existence is the source of truth (as in the HTTP
labeler): a rerun skips samples whose file exists, adds the index line of one written just before a crash and
sends only the rest to Ray. A worker that dies (a killed process, a lost node) is restarted by Ray and its task
run again (Ray Data's defaults: tasks retried, actors restarted without limit); its outputs reach the driver only
once, because only a finished task's output is delivered. If the driver dies, the job dies with it; the rerun
starts from the files. Ray Data's own checkpointing (skipping ids already present in a `write_*` sink) is not
used: the output is not a Ray datasink but the labeler's folder, and the driver's filter is the same idea.

Windows. The driver parses and filters the manifest itself (line numbers, repeated ids, refused paths: the
HTTP labeler's rules, `scalablemap.client.label`), streaming, and hands Ray `window` samples at a time, so its
memory does not grow with the manifest. The manifest may be a local path or a URI that pyarrow's file systems
read (s3://, gs://, hdfs://, abfs://, file://); a URI manifest is copied to a temp file in the output folder
first, and its image paths are taken relative to its folder URI.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import threading
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from scalablemap.client import _constants as C
from scalablemap.client.label import (
    DEFAULT_MAX_IMAGE_BYTES,
    FAILURES_NAME,
    INDEX_NAME,
    LabelSummary,
    LabelUsageError,
    Progress,
    _folder_lock,
    _geo_origin,
    _JsonlAppender,
    _now,
    _reason,
    _safe_text,
    load_index,
    output_path,
    remove_temp_files,
    resolve_sample_images,
    write_atomic,
)
from scalablemap.fleet.stages import (
    PredictorStage,
    ServerStage,
    StageOptions,
    is_uri,
    join_uri,
    prepare_rows,
)
from scalablemap.formats.manifest import ManifestError, count_manifest_lines, iter_manifest_lines

log = logging.getLogger("scalablemap.fleet")

DEFAULT_WINDOW = 5000  # samples per Ray Dataset: bounds the driver's memory and the object store's queue
DECODE_BATCH = 2  # samples per CPU task
DECODE_MEMORY = 512 * 1024 * 1024  # bytes reserved per CPU task (the worker with torch, six decoded images)


@dataclass(frozen=True)
class RayOptions:
    """How the job uses the cluster."""

    address: str | None = None  # None: $RAY_ADDRESS, else a local cluster started (and stopped) here
    num_actors: int | None = None  # model actors; default: one per GPU, else 1
    actor_cpus: float = 1.0
    decode_cpus: float = 1.0
    device: str = "auto"  # auto: cuda when the cluster has GPUs (num_gpus=1 per actor), else cpu
    batch_size: int | None = None  # samples per model call; default 16 on GPU, 4 on CPU
    window: int = DEFAULT_WINDOW


@dataclass(frozen=True)
class ModelChoice:
    """The checkpoint the actors load and what the output's `model` member says about it."""

    checkpoint: str | None
    preset: str
    cfg_json: str
    member: dict


def resolve_model(checkpoint: str | Path | None, preset: str = "nano") -> ModelChoice:
    """The checkpoint (or the embedded default for `nano`) read on the driver without loading the weights: its
    config and the `model` member the service would put in each prediction."""
    from scalablemap import __version__
    from scalablemap.model import checkpoint as ckpt
    from scalablemap.model.config import ModelConfig

    path = Path(checkpoint) if checkpoint is not None else None
    if path is None and preset == "nano":
        path = ckpt.default_checkpoint_path()
    if path is None:
        raise LabelUsageError(f"--checkpoint is required for preset {preset!r} (no embedded weights)")
    try:
        header = ckpt.read_header(path)
        cfg = ModelConfig.from_dict(json.loads(header["__metadata__"]["config"]))
    except (ckpt.CheckpointError, ValueError, TypeError) as e:
        raise LabelUsageError(f"--checkpoint {path}: {e}") from None
    sha = ckpt.file_sha256(path)
    member = {
        "preset": cfg.name,
        "checkpoint_sha256": sha,
        "weights": "checkpoint",
        "config_sha256": hashlib.sha256(cfg.to_json().encode()).hexdigest(),
        "version": __version__,
    }
    return ModelChoice(str(Path(path).resolve()), cfg.name, cfg.to_json(), member)


def _data_context():
    """Ray Data's context; its constructor sets attributes it deprecates itself (DeprecationWarnings from
    ray.data.context that would be errors under `-W error`), silenced here and only here."""
    import ray.data

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"ray\.data\.context")
        ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False  # the labeler draws its own
    return ctx


def _quiet_console() -> None:
    """Ray Data's INFO lines (per-dataset plans, resource use) go to its log file in the session folder
    (logs/ray-data/ray-data.log), not to the terminal, where the labeler draws its progress."""
    for h in logging.getLogger("ray.data").handlers:
        if not isinstance(h, logging.FileHandler) and "File" not in type(h).__name__:
            h.setLevel(logging.WARNING)


@contextlib.contextmanager
def ray_session(address: str | None):
    """Connect to `address` ($RAY_ADDRESS when None) or start a local cluster; stop it after if started here."""
    import ray

    started = False
    if not ray.is_initialized():
        kwargs = {} if (address or os.environ.get("RAY_ADDRESS")) else {"include_dashboard": False}
        ray.init(address=address, logging_level=logging.WARNING, **kwargs)
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


class _Source:
    """The manifest as a local file (a URI is copied into the output folder first) and the image path rule."""

    def __init__(self, manifest: str | Path, out_dir: Path, allow_outside: bool):
        self.shown = str(manifest)
        self.allow_outside = allow_outside
        self.tmp: Path | None = None
        if isinstance(manifest, str) and is_uri(manifest):
            self.base_uri = manifest.rsplit("/", 1)[0]
            self.tmp = out_dir / f".manifest.{os.getpid()}.{os.urandom(4).hex()}.tmp"
            try:
                self._copy(manifest, self.tmp)
            except (OSError, ValueError) as e:
                self.close()
                raise LabelUsageError(f"manifest {manifest}: {e}") from None
            self.path = self.tmp
            self.root = None
        else:
            p = Path(manifest)
            if not p.is_file():
                raise LabelUsageError(f"manifest {p} does not exist or is not a file")
            self.path = p
            self.root = p.resolve().parent
            self.base_uri = None

    @staticmethod
    def _copy(uri: str, dest: Path) -> None:
        from pyarrow import fs as pafs

        filesystem, path = pafs.FileSystem.from_uri(uri)
        info = filesystem.get_file_info(path)
        if info.type != pafs.FileType.File:
            raise ValueError("not found or not a regular file")
        with filesystem.open_input_stream(path) as src, dest.open("wb") as f:
            while chunk := src.read(1 << 20):
                f.write(chunk)

    def images(self, sample, line_no: int) -> dict[str, str]:
        if self.base_uri is None:
            paths = resolve_sample_images(
                sample.images, self.root, allow_outside=self.allow_outside, manifest=self.shown, line_no=line_no
            )
            return {cam: str(p) for cam, p in paths.items()}
        out = {}
        for cam, rel in sample.images.items():
            try:
                out[cam] = join_uri(self.base_uri, rel, allow_outside=self.allow_outside)
            except ValueError as e:
                raise ManifestError(self.shown, line_no, f"images.{cam}", str(e)) from None
        return out

    def fix(self, text: str) -> str:
        """An error text naming the temp copy names the URI instead."""
        return text.replace(str(self.tmp), self.shown) if self.tmp is not None else text

    def close(self) -> None:
        if self.tmp is not None:
            with contextlib.suppress(OSError):
                self.tmp.unlink()


def label_manifest_ray(
    manifest: str | Path,
    out_dir: str | Path,
    *,
    servers: Sequence[str] | None = None,
    checkpoint: str | Path | None = None,
    preset: str = "nano",
    ray_options: RayOptions | None = None,
    concurrency: int = 8,
    api_key: str | None = None,
    retries: int = C.DEFAULT_MAX_RETRIES,
    timeout: float | None = C.DEFAULT_TIMEOUT,
    score_threshold: float | None = None,
    max_elements: int | None = None,
    max_image_bytes: int | None = DEFAULT_MAX_IMAGE_BYTES,
    allow_outside_paths: bool = False,
    light_uploads: bool = True,
    crs: str = "ego",
    location: str | None = None,
    origin: tuple[float, float] | None = None,
    progress: Progress | None = None,
    stop: threading.Event | None = None,
) -> LabelSummary:
    """Label every sample of `manifest` into `out_dir` on Ray (see the module docstring): with `servers`, model
    actors call those services through the client; otherwise each actor loads `checkpoint` (default: the
    embedded nano weights). `light_uploads` (the HTTP labeler's default) reproduces its light uploads: each image
    downscaled to the model's input size with its intrinsics scaled, then decoded as the service decodes it;
    False decodes the files as they are (the HTTP labeler's --full-resolution). `crs` "wgs84" converts each
    output on the driver as the HTTP labeler does (`scalablemap.geo.to_wgs84`, the sample's ego_pose and the map
    origin of a nuScenes `location` or `origin` (lat, lon)). Setting `stop` ends the run after the batch being written (what is in flight is
    redone by the next run)."""
    ro = ray_options or RayOptions()
    out_dir = Path(out_dir)
    if concurrency < 1:
        raise LabelUsageError("--concurrency must be >= 1")
    if max_image_bytes is not None and max_image_bytes < 1:
        raise LabelUsageError("--max-image-bytes must be >= 1")
    if ro.window < 1 or (ro.batch_size is not None and ro.batch_size < 1):
        raise LabelUsageError("--window and --batch-size must be >= 1")
    if (ro.num_actors is not None and ro.num_actors < 1) or ro.actor_cpus < 0 or ro.decode_cpus <= 0:
        raise LabelUsageError("--num-actors must be >= 1, --actor-cpus >= 0 and --decode-cpus > 0")
    if ro.device not in ("auto", "cpu", "cuda"):
        raise LabelUsageError("--device must be auto, cpu or cuda")
    if out_dir.exists() and not out_dir.is_dir():
        raise LabelUsageError(f"--out {out_dir} exists and is not a folder")
    geo_origin = _geo_origin(crs, location, origin)
    model = None if servers else resolve_model(checkpoint, preset)
    out_dir.mkdir(parents=True, exist_ok=True)
    out_dir = out_dir.resolve()
    stop = stop or threading.Event()
    summary = LabelSummary()
    t0 = time.monotonic()
    with _folder_lock(out_dir):
        summary.temp_removed = remove_temp_files(out_dir)
        source = _Source(manifest, out_dir, allow_outside_paths)
        try:
            indexed = load_index(out_dir / INDEX_NAME)
            summary.total = count_manifest_lines(source.path)
            if progress is not None:
                progress.total = summary.total
            with ray_session(ro.address) as ray:
                index = _JsonlAppender(out_dir / INDEX_NAME, "a")
                failures = _JsonlAppender(out_dir / FAILURES_NAME, "w", strict=False)
                try:
                    _run(
                        ray,
                        source,
                        out_dir,
                        indexed,
                        index,
                        failures,
                        summary,
                        progress,
                        stop,
                        ro,
                        model,
                        servers,
                        StageOptions(
                            model.cfg_json if model else None,
                            max_image_bytes,
                            score_threshold,
                            max_elements,
                            light=light_uploads,
                        ),
                        dict(api_key=api_key, timeout=timeout, retries=retries, concurrency=concurrency),
                        (crs, geo_origin),
                    )
                finally:
                    index.close()
                    failures.close()
        finally:
            source.close()
            summary.seconds = time.monotonic() - t0
            if progress is not None:
                progress.finish()
    return summary


def _run(ray, source, out_dir, indexed, index, failures, summary, progress, stop, ro, model, servers, opts, http, geo):
    """Stream the manifest in windows through the pipeline; write as results arrive."""
    crs, geo_origin = geo
    georefs: dict[str, object] = {}  # sample id -> its GeoReference (--crs wgs84), for the current window

    def count(what: str) -> None:
        setattr(summary, what, getattr(summary, what) + 1)
        if progress is not None:
            progress.add(what)

    def fail(line_no, sample_id, record: dict) -> None:
        with contextlib.suppress(Exception):
            if "reason" in record:
                record["reason"] = source.fix(str(record["reason"]))
            failures.write({"sample_id": sample_id, "line": line_no, **record, "time": _now()})
        count("failed")

    resources = ray.cluster_resources()
    gpus = int(resources.get("GPU", 0))
    device = ro.device if ro.device != "auto" else ("cuda" if gpus > 0 and not servers else "cpu")
    if device == "cuda" and gpus == 0:
        raise LabelUsageError("--device cuda: the Ray cluster has no GPU")
    num_actors = ro.num_actors or (gpus if device == "cuda" else 1)
    batch_size = ro.batch_size or (16 if device == "cuda" else 4)
    _data_context()
    _quiet_console()

    first_line: dict[str, int] = {}
    window: list[dict] = []

    def run_window(rows: list[dict]) -> None:
        import ray.data

        ds = ray.data.from_items(rows, override_num_blocks=max(1, math.ceil(len(rows) / DECODE_BATCH)))
        ds = ds.map_batches(
            prepare_rows,
            fn_kwargs={"options": opts},
            batch_size=DECODE_BATCH,
            batch_format="numpy",
            num_cpus=ro.decode_cpus,
            memory=DECODE_MEMORY,  # also keeps this stage apart from the actors' (no operator fusion)
        )
        if servers:
            stage, ctor = ServerStage, dict(servers=list(servers), options=opts, **http)
        else:
            stage = PredictorStage
            ctor = dict(checkpoint=model.checkpoint, preset=model.preset, device=device, model_member=model.member)
            ctor["options"] = opts
        ds = ds.map_batches(
            stage,
            fn_constructor_kwargs=ctor,
            batch_size=batch_size,
            batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=num_actors),
            num_cpus=ro.actor_cpus,
            num_gpus=1 if device == "cuda" else 0,
        )
        written: set[str] = set()
        for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
            for i in range(len(batch["line"])):
                sid, line_no = str(batch["sample_id"][i]), int(batch["line"][i])
                if sid in written:  # never twice, whatever the engine delivers
                    continue
                written.add(sid)
                err = batch["error"][i]
                if err:
                    fail(line_no, sid, json.loads(err))
                    continue
                path = out_dir / str(batch["file"][i])
                try:
                    data = bytes(batch["geojson"][i])
                    if geo_origin is not None:
                        from scalablemap.formats.geojson import to_wgs84

                        doc = to_wgs84(json.loads(data), georefs.pop(sid))
                        data = json.dumps(doc, ensure_ascii=False, allow_nan=False).encode("utf-8")
                    write_atomic(path, data)
                except Exception as e:  # a full disk, a pose the conversion refuses
                    fail(line_no, sid, _reason(e))
                    continue
                index.write(
                    {
                        "sample_id": sid,
                        "file": path.name,
                        "status": "ok",
                        "server": str(batch["server"][i]),
                        "ms": float(batch["ms"][i]),
                        "request_id": None,
                        "elements": int(batch["elements"][i]),
                        "crs": crs,
                        "line": line_no,
                        "time": _now(),
                    }
                )
                indexed.add(sid)
                summary.by_server[str(batch["server"][i])] += 1
                count("ok")
            if stop.is_set():
                summary.interrupted = True
                return

    for ml in iter_manifest_lines(source.path):
        if stop.is_set():
            summary.interrupted = True
            break
        if ml.error is not None:
            fail(ml.line_no, ml.error.sample_id, _reason(ml.error))
            continue
        sid = ml.sample.sample_id
        try:
            if sid in first_line:
                raise ManifestError(
                    source.shown,
                    ml.line_no,
                    "sample_id",
                    f"duplicate sample_id {_safe_text(sid, 200)!r} (first on line {first_line[sid]}); line ignored",
                    sid,
                )
            first_line[sid] = ml.line_no
            path = output_path(out_dir, sid)
            if path.exists():
                if sid not in indexed:  # written just before a crash, index line lost
                    index.write(
                        {
                            "sample_id": sid,
                            "file": path.name,
                            "status": "ok",
                            "server": None,
                            "ms": None,
                            "recovered": True,
                            "time": _now(),
                        }
                    )
                    indexed.add(sid)
                    summary.recovered += 1
                count("skipped")
                continue
            if geo_origin is not None:  # before the job: a sample that cannot be converted costs no inference
                if ml.sample.ego_pose is None:
                    raise ManifestError(
                        source.shown,
                        ml.line_no,
                        "ego_pose",
                        "--crs wgs84 needs the sample's ego_pose (ego -> global)",
                        sid,
                    )
                from scalablemap.geo import GeoReference

                georefs[sid] = GeoReference(ml.sample.ego_pose, geo_origin)
            calib = ml.sample.calibration().model_copy(update={"sample_id": sid})
            row = {
                "line": ml.line_no,
                "sample_id": sid,
                "file": path.name,
                "images": json.dumps(source.images(ml.sample, ml.line_no)),
                "calibration": calib.model_dump_json(),
            }
        except Exception as e:  # one line never ends the run
            fail(ml.line_no, sid, _reason(e))
            continue
        window.append(row)
        if len(window) >= ro.window:
            run_window(window)
            window = []
            georefs.clear()  # samples of the window that did not come back failed (recorded)
    if window and not stop.is_set():
        run_window(window)
    if stop.is_set():
        summary.interrupted = True


__all__ = ["DEFAULT_WINDOW", "ModelChoice", "RayOptions", "label_manifest_ray", "ray_session", "resolve_model"]
