"""`scalablemap label --engine ray`: the driver. Reads the manifest, runs Ray Data, writes the labeler's layout.

    manifest lines (driver) -> from_items (a window of samples) -> map_batches(prepare_rows)   CPU tasks
        -> map_batches(PredictorStage | ServerStage, ActorPoolStrategy)                          model actors
        -> iter_batches (driver) -> <name>.geojson (atomic), index.jsonl, failures.jsonl

The output folder is the HTTP labeler's, written through the same labeling core (`scalablemap.labeling`: the
options, the folder's run, the walk over the manifest, the stop rules, the summary): one GeoJSON per sample
named `safe_name(sample_id)`, written atomically by the driver; `index.jsonl` appended per finished sample;
`failures.jsonl` rewritten per run; the folder lock; one frame per folder. Either labeler resumes the other's
folder. Every coordinate is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle
on the ground), or WGS 84 with `--crs wgs84`. This module keeps only what is Ray's: the windows and the pipeline.

Exactly once. The driver is the only writer, and the file's existence is the source of truth (as in the HTTP
labeler): a rerun skips samples whose file exists, adds the index line of one written just before a crash and
sends only the rest to Ray. A worker that dies (a killed process, a lost node) is restarted by Ray and its task
run again (Ray Data's defaults: tasks retried, actors restarted without limit); its outputs reach the driver only
once, because only a finished task's output is delivered. If the driver dies, the job dies with it; the rerun
starts from the files. Ray Data's own checkpointing (skipping ids already present in a `write_*` sink) is not
used: the output is not a Ray datasink but the labeler's folder, and the driver's filter is the same idea.

Windows. The driver walks the manifest itself (`LabelRun.jobs`: line numbers, repeated ids, refused paths, the
HTTP labeler's rules), streaming, and hands Ray `window` samples at a time, so its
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
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from scalablemap.fleet.stages import (
    PredictorStage,
    ServerStage,
    StageOptions,
    is_uri,
    join_uri,
    prepare_rows,
)
from scalablemap.formats.manifest import ManifestError, count_manifest_lines
from scalablemap.labeling import (
    Job,
    LabelOptions,
    LabelRun,
    LabelSummary,
    LabelUsageError,
    Progress,
    open_label_run,
    options_with,
    resolve_sample_images,
)

log = logging.getLogger("scalablemap.fleet")

# Ray Data starts its model actors with max_restarts=-1 and hands them its context and map function through the
# object store; Ray core (2.47 and later) then logs, at ERROR level from C++ on the driver's stderr, that such an
# actor's restart would fail if those objects were lost (ray-project/ray#53727). They are the driver's and live
# as long as the job (a killed actor is restarted: tests/test_fleet_ray.py), so the line is no failure of the run.
RAY_RESTART_NOTE = (
    "Ray's 'core_worker.cc ... E ... has constructor arguments in the object store and max_restarts > 0' line is "
    "Ray's notice about restarting Ray Data's actors, not an error of this run (docs/fleet.md)"
)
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

    def validate(self) -> None:
        """LabelUsageError naming the Ray option whose value cannot be used."""
        if self.window < 1 or (self.batch_size is not None and self.batch_size < 1):
            raise LabelUsageError("--window and --batch-size must be >= 1")
        if (self.num_actors is not None and self.num_actors < 1) or self.actor_cpus < 0 or self.decode_cpus <= 0:
            raise LabelUsageError("--num-actors must be >= 1, --actor-cpus >= 0 and --decode-cpus > 0")
        if self.device not in ("auto", "cpu", "cuda"):
            raise LabelUsageError("--device must be auto, cpu or cuda")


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
    from scalablemap.formats.mapworld import window_member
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
        **window_member(cfg.x_range, cfg.y_range),  # as the service's member: the frame window of the elements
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
    (logs/ray-data/ray-data.log), not to the terminal, where the labeler draws its progress: its handlers that
    write to a stream (the terminal's; a logging.FileHandler writes to a file) keep WARNING and above. Ray Data
    configures that logger when it is imported (RAY_DATA_LOGGING_CONFIG replaces the whole configuration)."""
    for h in logging.getLogger("ray.data").handlers:
        if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler):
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


@dataclass
class _Driver:
    """What the driver holds for one job: the run over the output folder, the source, and Ray's plan."""

    ray: object
    run: LabelRun
    source: _Source
    ro: RayOptions
    model: ModelChoice | None
    servers: list[str] | None
    stage: StageOptions
    device: str = "cpu"
    num_actors: int = 1
    batch_size: int = 4

    def plan(self) -> None:
        """The device, the number of model actors and the batch size, from the cluster's resources."""
        gpus = int(self.ray.cluster_resources().get("GPU", 0))
        ro = self.ro
        self.device = ro.device if ro.device != "auto" else ("cuda" if gpus > 0 and not self.servers else "cpu")
        if self.device == "cuda" and gpus == 0:
            raise LabelUsageError("--device cuda: the Ray cluster has no GPU")
        self.num_actors = ro.num_actors or (gpus if self.device == "cuda" else 1)
        self.batch_size = ro.batch_size or (16 if self.device == "cuda" else 4)

    def model_stage(self) -> tuple[type, dict]:
        if self.servers:
            o = self.run.options
            http = dict(api_key=o.api_key, timeout=o.timeout, retries=o.retries, concurrency=o.concurrency)
            http.update(traceparent=o.traceparent, tracestate=o.tracestate)
            return ServerStage, dict(servers=list(self.servers), options=self.stage, **http)
        m = self.model
        ctor = dict(checkpoint=m.checkpoint, preset=m.preset, device=self.device, model_member=m.member)
        return PredictorStage, {**ctor, "options": self.stage}


def _row(job: Job) -> dict:
    calib = job.calibration.model_copy(update={"sample_id": job.sample_id})
    return {
        "line": job.line_no,
        "sample_id": job.sample_id,
        "file": job.path.name,
        "images": json.dumps(job.images),
        "calibration": calib.model_dump_json(),
    }


def _walk(d: _Driver) -> None:
    """Stream the manifest's jobs in windows through the pipeline."""
    window: dict[str, Job] = {}
    src = d.source
    for job in d.run.jobs(src.path, src.images, shown=src.shown):
        if job is None:
            continue
        window[job.sample_id] = job
        if len(window) >= d.ro.window:
            _run_window(d, window)
            window = {}  # samples of the window that did not come back failed (recorded)
    if window and not d.run.stop.is_set():
        _run_window(d, window)
    if d.run.stop.is_set():
        d.run.summary.interrupted = True


def _run_window(d: _Driver, jobs: dict[str, Job]) -> None:
    import ray.data

    rows = [_row(j) for j in jobs.values()]
    ds = ray.data.from_items(rows, override_num_blocks=max(1, math.ceil(len(rows) / DECODE_BATCH)))
    ds = ds.map_batches(
        prepare_rows,
        fn_kwargs={"options": d.stage},
        batch_size=DECODE_BATCH,
        batch_format="numpy",
        num_cpus=d.ro.decode_cpus,
        memory=DECODE_MEMORY,  # also keeps this stage apart from the actors' (no operator fusion)
    )
    stage, ctor = d.model_stage()
    ds = ds.map_batches(
        stage,
        fn_constructor_kwargs=ctor,
        batch_size=d.batch_size,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=d.num_actors),
        num_cpus=d.ro.actor_cpus,
        num_gpus=1 if d.device == "cuda" else 0,
    )
    written: set[str] = set()
    for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
        for i in range(len(batch["line"])):
            _deliver(d, batch, i, jobs, written)
        if d.run.stop.is_set():
            d.run.summary.interrupted = True
            return


def _deliver(d: _Driver, batch: dict, i: int, jobs: dict[str, Job], written: set[str]) -> None:
    """One result of the model stage: its file and index line, or its failure record."""
    sid = str(batch["sample_id"][i])
    if sid in written or sid not in jobs:  # never twice, whatever the engine delivers
        return
    written.add(sid)
    job = jobs[sid]
    err = batch["error"][i]
    if err:
        d.run.fail(job.line_no, sid, json.loads(err))
        return
    try:
        d.run.write_output(job, bytes(batch["geojson"][i]))
    except Exception as e:  # a full disk, a pose the conversion refuses
        d.run.fail(job.line_no, sid, e)
        return
    server = str(batch["server"][i])
    d.run.record_ok(job, server=server, ms=float(batch["ms"][i]), elements=int(batch["elements"][i]))


def _check_servers(servers: Sequence[str]) -> None:
    """A --server URL the client cannot use is a usage error before Ray starts (not an actor's traceback)."""
    from scalablemap.client import InvalidInputError, MapClient

    try:
        MapClient(list(servers)).close()  # checks every base URL; no request is sent
    except InvalidInputError as e:
        raise LabelUsageError(f"--server: {e}") from None


def label_manifest_ray(
    manifest: str | Path,
    out_dir: str | Path,
    options: LabelOptions | None = None,
    *,
    servers: Sequence[str] | None = None,
    checkpoint: str | Path | None = None,
    preset: str = "nano",
    ray_options: RayOptions | None = None,
    progress: Progress | None = None,
    stop: threading.Event | None = None,
    **changes,
) -> LabelSummary:
    """Label every sample of `manifest` into `out_dir` on Ray (see the module docstring) with the labelers'
    `options` (`scalablemap.labeling.LabelOptions`; keyword arguments change single fields). With `servers`,
    model actors call those services through the client; otherwise each actor loads `checkpoint` (default: the
    embedded nano weights). `light_uploads` (the HTTP labeler's default) reproduces its light uploads: each image
    downscaled to the model's input size with its intrinsics scaled, then decoded as the service decodes it;
    False decodes the files as they are (--full-resolution), within the service's image limits. Setting `stop`
    ends the run after the batch being written (what is in flight is redone by the next run)."""
    options = options_with(options, **changes)
    options.validate()
    ro = ray_options or RayOptions()
    ro.validate()
    model = None if servers else resolve_model(checkpoint, preset)
    if servers:
        _check_servers(servers)
    stage = StageOptions(
        model.cfg_json if model else None,
        options.max_image_bytes,
        options.score_threshold,
        options.max_elements,
        light=options.light_uploads,
    )
    if not (isinstance(manifest, str) and is_uri(manifest)) and not Path(manifest).is_file():
        raise LabelUsageError(f"--manifest {manifest} does not exist or is not a file")
    with open_label_run(out_dir, options, progress=progress, stop=stop or threading.Event()) as run:
        source = _Source(manifest, run.out_dir, options.allow_outside_paths)
        try:
            run.path_alias = (str(source.tmp), source.shown) if source.tmp is not None else None
            run.set_total(count_manifest_lines(source.path))
            with ray_session(ro.address) as ray:
                d = _Driver(ray, run, source, ro, model, list(servers) if servers else None, stage)
                d.plan()
                _data_context()
                _quiet_console()
                _walk(d)
                run.summary.notes.append(RAY_RESTART_NOTE)
        finally:
            source.close()
    return run.summary


__all__ = ["DEFAULT_WINDOW", "ModelChoice", "RayOptions", "label_manifest_ray", "ray_session", "resolve_model"]
