"""The labeling core that both labelers share (torch-free): options, the output folder's run, the manifest walk.

`scalablemap label` has two engines: `scalablemap.client.label` (an asyncio HTTP loop over one or more servers)
and `scalablemap.fleet` (a Ray Data pipeline). Everything they have in common lives here, once:

- `LabelOptions`: one options object for what both engines take (requests, limits, paths, frame, stop rules),
  validated in one place, and `add_label_arguments` / `options_from_args`, its command-line arguments;
- `open_label_run`: the output folder for one run (`scalablemap.labelfolder` owns its layout): the lock, temp
  files of an interrupted run removed, `--overwrite`, the frame check (a folder holds one frame: resuming it in
  another is refused), the index loaded, `index.jsonl` and `failures.jsonl` opened;
- `LabelRun.jobs`: the walk over the manifest that yields the jobs left to do (a bad line, a repeated sample id,
  an image path refused, a sample without the `ego_pose` that `--crs wgs84` needs are failures recorded here,
  before any inference; a finished sample is skipped, its index line recovered if a crash lost it);
- `LabelRun.write_output` / `record_ok` / `fail`: the sample file written atomically (converted to WGS 84 with
  `--crs wgs84`), its index line, a failure record, and the stop rules: a 401 or 403 stops the run at once, so
  do `max_consecutive_failures` connection failures in a row (whatever the server); a rerun resumes;
- `LabelSummary` (the summary both print: counts, the frame actually written, failures grouped by kind) and
  `Progress` (the progress bar on stderr).

Coordinates: the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the ground), or
with `--crs wgs84` RFC 7946 WGS 84 [lon, lat] degrees.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import json
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from scalablemap.console import error_line, usage_error
from scalablemap.formats.geojson import ANSWER_CONTRACT
from scalablemap.formats.manifest import ManifestError, iter_manifest_lines
from scalablemap.imaging import DEFAULT_MAX_IMAGE_BYTES
from scalablemap.labelfolder import (
    EGO,
    FAILURES_NAME,
    FRAME_WORDS,
    INDEX_NAME,
    WGS84,
    LabelFolderError,
    clear_folder,
    document_frame,
    folder_contract,
    folder_frame,
    folder_lock,
    folder_origin,
    load_index,
    output_path,
    remove_temp_files,
    write_atomic,
)
from scalablemap.tracecontext import TRACEPARENT_ENV, TRACESTATE_ENV, trace_headers

API_KEY_ENV = "SCALABLEMAP_API_KEY"
DEFAULT_CONCURRENCY = 8
DEFAULT_RETRIES = 5  # the labeler's retries per sample after the first try (the client library's default is 3)
DEFAULT_TIMEOUT = 60.0  # per-try timeout in seconds
DEFAULT_MAX_CONSECUTIVE_FAILURES = 10
MAX_RECORD_TEXT = 4000  # characters of one text value in a failures.jsonl record
STOP_STATUSES = frozenset({401, 403})  # the key is refused: every other sample would be refused too


class LabelUsageError(Exception):
    """Bad arguments or an unusable output folder (exit status 2)."""


class LabelJobError(Exception):
    """The engine's job failed as a whole (exit status 1); what was written is kept, a rerun resumes."""


# --- records that cannot fail ------------------------------------------------------------------------------------
def safe_str(value: object) -> str:
    """str(value), or a stand-in when its __str__ raises (or returns something that is not a str)."""
    try:
        text = value if isinstance(value, str) else str(value)
        if not isinstance(text, str):
            raise TypeError
        return text
    except Exception:
        return f"<{type_name(value)} whose str() failed>"


def type_name(value: object) -> str:
    try:
        return str(type(value).__name__)
    except Exception:  # pragma: no cover - a metaclass with a hostile __name__
        return "object"


def safe_text(value: str, cap: int = MAX_RECORD_TEXT) -> str:
    """Valid Unicode of at most about `cap` characters: lone surrogates become backslash escapes."""
    more = len(value) - cap
    if more > 0:
        value = value[:cap]
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        value = value.encode("utf-8", "backslashreplace").decode("utf-8")
    return value + (f"... ({more} more characters)" if more > 0 else "")


def jsonable(value: object, depth: int = 0) -> object:
    """A copy of `value` that json.dumps(allow_nan=False) writes and UTF-8 encodes whatever `value` was: valid
    text of bounded length, at most 50 items per container and 4 levels, finite numbers, other values as text."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int):
        return int(value) if -(2**63) <= value < 2**63 else f"<int of {value.bit_length()} bits>"
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else safe_str(value)
    if isinstance(value, str):
        return safe_text(value)
    if isinstance(value, dict) and depth < 4:
        out = {}
        for k, v in list(value.items())[:50]:
            key = k if isinstance(k, str) else safe_str(k)
            out[safe_text(key, 200)] = jsonable(v, depth + 1)
        return out
    if isinstance(value, (list, tuple)) and depth < 4:
        return [jsonable(v, depth + 1) for v in list(value)[:50]]
    return safe_text(safe_str(value))


class JsonlAppender:
    """One JSON object per line, flushed per line. With `strict=False` (failures.jsonl) `write` never raises: the
    record is made JSON-safe first (`jsonable`), and a record that still cannot be written is reported once on
    stderr and counted in `lost`."""

    def __init__(self, path: Path, mode: str = "a", *, strict: bool = True):
        self._f = Path(path).open(mode, encoding="utf-8", errors="backslashreplace")
        self._strict = strict
        self.lost = 0

    def write(self, doc: dict) -> None:
        if self._strict:
            self._f.write(json.dumps(doc, ensure_ascii=False, separators=(",", ":")) + "\n")
            self._f.flush()
            return
        try:
            try:
                line = json.dumps(jsonable(doc), ensure_ascii=False, allow_nan=False, separators=(",", ":"))
            except Exception:
                line = json.dumps({"error": "UnwritableRecord", "reason": "this failure record could not be written"})
            self._f.write(line + "\n")
            self._f.flush()
        except Exception as e:  # a full disk: keep labelling, say so once
            self.lost += 1
            if self.lost == 1:
                with contextlib.suppress(Exception):
                    print(f"scalablemap label: cannot write {self._f.name}: {safe_str(e)}", file=sys.stderr)

    def close(self) -> None:
        self._f.close()


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def reason(exc: BaseException) -> dict:
    """A failure record's error (the exception's type), reason (its text) and field where known; never raises.
    The engines add what only they know (the HTTP status, a connection failure's `kind`)."""
    doc: dict = {"error": type_name(exc), "reason": safe_str(exc)}
    with contextlib.suppress(Exception):
        if isinstance(exc, ManifestError) and exc.field:
            doc["field"] = exc.field
    return doc


# --- options ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LabelOptions:
    """What both engines take. `crs` "wgs84" writes RFC 7946 WGS 84 with the map origin of a nuScenes `location`
    or `origin` (lat, lon) degrees; `overwrite` relabels a folder from scratch (its earlier files removed)."""

    concurrency: int = DEFAULT_CONCURRENCY  # requests in flight (the Ray engine: per model actor, with servers)
    api_key: str | None = None
    retries: int = DEFAULT_RETRIES
    timeout: float | None = DEFAULT_TIMEOUT
    score_threshold: float | None = None
    max_elements: int | None = None
    max_image_bytes: int | None = DEFAULT_MAX_IMAGE_BYTES  # None: no cap on an image file's size
    allow_outside_paths: bool = False
    light_uploads: bool = True
    crs: str = EGO
    location: str | None = None
    origin: tuple[float, float] | None = None
    overwrite: bool = False
    max_consecutive_failures: int = DEFAULT_MAX_CONSECUTIVE_FAILURES
    # the W3C trace context every request of the run carries (scalablemap.tracecontext); None: the current
    # OpenTelemetry context, when opentelemetry-api is installed
    traceparent: str | None = None
    tracestate: str | None = None

    def validate(self) -> None:
        """LabelUsageError naming the option whose value cannot be used."""
        checks = [
            (isinstance(self.concurrency, int) and self.concurrency >= 1, "--concurrency must be >= 1"),
            (isinstance(self.retries, int) and self.retries >= 0, "--retries must be >= 0"),
            (self.timeout is None or self.timeout > 0, "--timeout must be > 0"),
            (self.max_image_bytes is None or self.max_image_bytes >= 1, "--max-image-bytes must be >= 1"),
            (self.max_elements is None or self.max_elements >= 1, "--max-elements must be >= 1"),
            (self.max_consecutive_failures >= 1, "--max-consecutive-failures must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise LabelUsageError(message)
        if self.traceparent is not None or self.tracestate is not None:
            try:
                trace_headers(self.traceparent, self.tracestate)
            except ValueError as e:
                raise LabelUsageError(f"--traceparent: {e}") from None
        self.geo_origin()

    def geo_origin(self):
        """The map origin (`scalablemap.geo.MapOrigin`) for `crs` "wgs84", None for "ego"; LabelUsageError when
        the options do not fit or pyproj (the [geo] extra) is missing."""
        if self.crs not in (EGO, WGS84):
            raise LabelUsageError(f"--crs must be 'ego' or 'wgs84', got {self.crs!r}")
        if self.crs == EGO:
            if self.location is not None or self.origin is not None:
                raise LabelUsageError("--location and --origin need --crs wgs84")
            return None
        from scalablemap._extras import MissingDependency, require
        from scalablemap.geo import GeoError, MapOrigin

        try:
            require("pyproj", extra="geo", what="WGS 84 output (--crs wgs84)")
        except MissingDependency as e:
            raise LabelUsageError(str(e)) from None
        if (self.location is None) == (self.origin is None):
            raise LabelUsageError(
                "--crs wgs84 needs exactly one of --location NAME (a nuScenes map) or --origin LAT,LON"
            )
        try:
            if self.location is not None:
                return MapOrigin.nuscenes(self.location)
            return MapOrigin(float(self.origin[0]), float(self.origin[1]))
        except GeoError as e:
            raise LabelUsageError(f"--{'location' if self.location is not None else 'origin'}: {e.message}") from None


def options_with(options: LabelOptions | None, **changes: Any) -> LabelOptions:
    """`options` (default LabelOptions()) with keyword changes; LabelUsageError naming an unknown option."""
    base = options or LabelOptions()
    unknown = sorted(set(changes) - set(LabelOptions.__dataclass_fields__))
    if unknown:
        raise LabelUsageError(f"unknown labeling option(s): {', '.join(unknown)}")
    return dataclasses.replace(base, **changes) if changes else base


# --- progress and summary --------------------------------------------------------------------------------------
def fmt_eta(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "--:--"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
    """A plain-text progress bar on stderr: samples/s (over this run's labelled samples) and ETA."""

    def __init__(
        self, total: int | None, stream: TextIO = sys.stderr, *, enabled: bool = True, interval: float | None = None
    ):
        self.total = total
        self.stream = stream
        self.enabled = enabled
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.interval = interval if interval is not None else (0.2 if self.tty else 10.0)
        self.t0 = time.monotonic()
        self._last = 0.0
        self.counts: Counter = Counter()

    def add(self, what: str) -> None:
        self.counts[what] += 1
        self.maybe_draw()

    def rate(self) -> float:
        dt = time.monotonic() - self.t0
        return self.counts["ok"] / dt if dt > 0 else 0.0

    def line(self) -> str:
        c = self.counts
        seen = c["ok"] + c["skipped"] + c["failed"]
        rate = self.rate()
        if self.total:
            frac = min(seen / self.total, 1.0)
            bar = "#" * int(frac * 24) + "." * (24 - int(frac * 24))
            left = max(self.total - seen, 0)
            eta = fmt_eta(left / rate if rate > 0 else (0.0 if left == 0 else None))
            head = f"[{bar}] {seen}/{self.total} {frac * 100:5.1f}%"
        else:
            head, eta = f"{seen}", "--:--"
        return f"{head}  {rate:6.2f} samples/s  ETA {eta}  ok {c['ok']}  skipped {c['skipped']}  failed {c['failed']}"

    def maybe_draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        t = time.monotonic()
        if not force and t - self._last < self.interval:
            return
        self._last = t
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def finish(self) -> None:
        if self.enabled:
            self.maybe_draw(force=True)
            if self.tty:
                self.stream.write("\n")
                self.stream.flush()


def failure_kind(record: dict) -> str:
    """How failures are grouped in the summary: the error type, with its HTTP status or field when it has one."""
    kind = str(record.get("error") or "Error")
    if record.get("status") is not None:
        return f"{kind} (HTTP {record['status']})"
    if record.get("field"):
        return f"{kind} ({record['field']})"
    return kind


@dataclass
class LabelSummary:
    total: int = 0
    ok: int = 0
    skipped: int = 0
    failed: int = 0
    recovered: int = 0
    temp_removed: int = 0
    overwritten: int = 0
    interrupted: bool = False
    stopped: str | None = None  # why the run stopped early (a refused key, unreachable servers)
    seconds: float = 0.0
    by_server: Counter = field(default_factory=Counter)
    crs: str = EGO  # the frame this run wrote
    kinds: dict = field(default_factory=dict)  # failure kind -> [count, the first one's text]
    notes: list = field(default_factory=list)  # what the engine adds at the end (one line each)

    @property
    def success(self) -> bool:
        return self.failed == 0 and not self.interrupted and self.stopped is None

    def add_failure(self, line_no: int | None, sample_id: Any, record: dict) -> None:
        kind = failure_kind(record)
        if kind not in self.kinds:
            where = f"line {line_no}" + (f" ({safe_text(str(sample_id), 80)})" if sample_id else "")
            self.kinds[kind] = [0, f"{where}: {safe_text(str(record.get('reason', '')), 240)}"]
        self.kinds[kind][0] += 1

    def text(self, out_dir: Path) -> str:
        rate = self.ok / self.seconds if self.seconds > 0 else 0.0
        lines = [
            f"labelled {self.ok}, skipped {self.skipped} (already done), failed {self.failed}"
            f" of {self.total} samples in {self.seconds:.1f} s ({rate:.2f} samples/s)"
            + ("; INTERRUPTED" if self.interrupted and self.stopped is None else ""),
        ]
        if self.stopped:
            lines.append(f"STOPPED: {self.stopped}")
        if self.by_server:
            lines.append("by server: " + ", ".join(f"{s} {n}" for s, n in sorted(self.by_server.items())))
        if self.recovered or self.temp_removed:
            lines.append(f"resume: {self.recovered} index lines recovered, {self.temp_removed} temp files removed")
        if self.overwritten:
            lines.append(f"--overwrite: {self.overwritten} earlier sample files removed first")
        frame = "WGS 84 [lon, lat] degrees" if self.crs == WGS84 else "ego frame: x forward, y left, metres"
        lines.append(f"output: {out_dir} ({frame}); index {out_dir / INDEX_NAME}")
        if self.failed:
            lines.append(f"failures: {out_dir / FAILURES_NAME}; by kind, with the first of each:")
            for kind, (n, first) in list(self.kinds.items())[:6]:
                lines.append(f"  {kind}: {n}, first {first}")
            if len(self.kinds) > 6:
                lines.append(f"  ... and {len(self.kinds) - 6} more kinds")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


# --- the walk and the run --------------------------------------------------------------------------------------
def resolve_sample_images(
    images: dict, root: Path, *, allow_outside: bool = False, manifest: Path | str = "<manifest>", line_no=None
) -> dict[str, Path]:
    """camera -> image path, each relative to the manifest's folder `root` (resolved). Without `allow_outside`, an
    absolute path or one that resolves (through '..' or symlinks) outside `root` is a ManifestError naming the
    line and the field `images.<camera>`; with it, absolute paths are kept and relative ones joined to `root`."""
    out: dict[str, Path] = {}
    for cam, rel in images.items():
        where = f"images.{cam}"
        shown = repr(rel if len(rel) <= 200 else rel[:200] + "...")
        if "\x00" in rel:
            raise ManifestError(manifest, line_no, where, f"image path {shown} contains a NUL character")
        p = Path(rel)
        hint = " (--allow-outside-paths allows it)"
        if p.is_absolute() and not allow_outside:
            message = f"absolute image path {shown} refused: paths are relative to the manifest's folder{hint}"
            raise ManifestError(manifest, line_no, where, message)
        full = p if p.is_absolute() else root / p
        if not allow_outside:
            try:
                resolved = full.resolve()
            except (OSError, RuntimeError, ValueError) as e:  # a symlink loop, a name too long
                raise ManifestError(manifest, line_no, where, f"cannot resolve image path {shown}: {e}") from None
            if not resolved.is_relative_to(root):
                message = f"image path {shown} resolves to {resolved}, outside the manifest's folder {root}{hint}"
                raise ManifestError(manifest, line_no, where, message)
            full = resolved
        out[cam] = full
    return out


@dataclass(frozen=True)
class Job:
    """One sample left to label: its line, id, output file, images (as the engine resolved them), calibration
    and, with --crs wgs84, its georeference (`scalablemap.geo.GeoReference`)."""

    line_no: int
    sample_id: str
    path: Path
    images: dict
    calibration: Any
    georef: Any = None


class LabelRun:
    """One run over one output folder (made by `open_label_run`): the walk, the writes and the stop rules."""

    def __init__(self, out_dir: Path, options: LabelOptions, *, progress: Progress | None, stop, geo_origin):
        self.out_dir = out_dir
        self.options = options
        self.progress = progress
        self.stop = stop  # an asyncio.Event or a threading.Event: set() and is_set()
        self.geo_origin = geo_origin
        self.summary = LabelSummary(crs=options.crs)
        self.indexed: set[str] = set()
        self.index: JsonlAppender | None = None
        self.failures: JsonlAppender | None = None
        self.first_line: dict[str, int] = {}  # sample id -> the line it was first seen on in this run
        self.connection_failures = 0  # in a row, whatever the server
        self.path_alias: tuple[str, str] | None = None  # (a temp copy's path, the name the user gave) in reasons

    def set_total(self, total: int) -> None:
        self.summary.total = total
        if self.progress is not None:
            self.progress.total = total

    def count(self, what: str) -> None:
        setattr(self.summary, what, getattr(self.summary, what) + 1)
        if self.progress is not None:
            self.progress.add(what)

    def jobs(self, manifest: Path, resolve_images: Callable[[Any, int], dict], *, shown=None) -> Iterator[Job | None]:
        """The jobs of the manifest's samples left to do, in order; every other line is recorded here (skipped,
        recovered or failed). Yields None after every 256 lines without a job, so that an asyncio caller can
        let its workers run. Stops (summary.interrupted) when `stop` is set."""
        shown = manifest if shown is None else shown
        idle = 0
        for ml in iter_manifest_lines(manifest):
            if self.stop.is_set():
                self.summary.interrupted = True
                return
            job = None
            if ml.error is not None:
                self.fail(ml.line_no, ml.error.sample_id, ml.error)
            else:
                try:
                    job = self._job(ml, resolve_images, shown)
                except Exception as e:  # one line never ends the run
                    self.fail(ml.line_no, getattr(ml.sample, "sample_id", None), e)
            idle = 0 if job is not None else idle + 1
            if job is not None or idle % 256 == 0:
                yield job

    def _job(self, ml, resolve_images, shown) -> Job | None:
        """The job of a valid line, or None when its sample is done already; raises on a repeated sample id, a
        missing ego_pose with --crs wgs84 and image paths that are refused."""
        sample = ml.sample
        sid = sample.sample_id
        if sid in self.first_line:
            message = (
                f"duplicate sample_id {safe_text(sid, 200)!r} (first on line {self.first_line[sid]}); line ignored"
            )
            raise ManifestError(shown, ml.line_no, "sample_id", message, sid)
        self.first_line[sid] = ml.line_no
        path = output_path(self.out_dir, sid)
        if path.exists():
            self._recover(sid, path)
            self.count("skipped")
            return None
        georef = None
        if self.geo_origin is not None:  # before the request: a sample that cannot be converted costs no inference
            if sample.ego_pose is None:
                message = "--crs wgs84 needs the sample's ego_pose (ego -> global)"
                raise ManifestError(shown, ml.line_no, "ego_pose", message, sid)
            from scalablemap.geo import GeoReference

            georef = GeoReference(sample.ego_pose, self.geo_origin)
        images = resolve_images(sample, ml.line_no)
        return Job(ml.line_no, sid, path, images, sample.calibration(), georef)

    def _recover(self, sid: str, path: Path) -> None:
        """The index line of a sample whose file was written just before a crash (its line lost)."""
        if sid in self.indexed:
            return
        crs = self.options.crs
        with contextlib.suppress(OSError, ValueError):
            crs = document_frame(json.loads(path.read_bytes()))
        line = {"sample_id": sid, "file": path.name, "status": "ok", "server": None, "ms": None}
        self.index.write({**line, "recovered": True, "crs": crs, "time": now()})
        self.indexed.add(sid)
        self.summary.recovered += 1

    def write_output(self, job: Job, doc: dict | bytes) -> None:
        """The sample's file, written atomically: `doc` (a GeoJSON document, or its UTF-8 bytes) as it is in the
        ego frame, converted with the job's georeference for --crs wgs84."""
        if job.georef is not None:
            from scalablemap.formats.geojson import to_wgs84

            doc = to_wgs84(json.loads(doc) if isinstance(doc, bytes) else doc, job.georef)
        data = doc if isinstance(doc, bytes) else json.dumps(doc, ensure_ascii=False, allow_nan=False).encode("utf-8")
        write_atomic(job.path, data)

    def record_ok(self, job: Job, *, server: str | None, ms: float | None, request_id=None, elements: int) -> None:
        line = {"sample_id": job.sample_id, "file": job.path.name, "status": "ok", "server": server, "ms": ms}
        line |= {"request_id": request_id, "elements": elements, "crs": self.options.crs, "line": job.line_no}
        self.index.write({**line, "time": now()})
        self.indexed.add(job.sample_id)
        self.summary.by_server[server] += 1
        self.connection_failures = 0
        self.count("ok")

    def fail(self, line_no: int | None, sample_id: Any, failure: BaseException | dict) -> None:
        """Record one failure (an exception, or a failure record made by the engine); never raises. Applies the
        stop rules: a refused key (401/403), or too many connection failures in a row, stops the run."""
        with contextlib.suppress(Exception):
            record = dict(failure) if isinstance(failure, dict) else reason(failure)
            if self.path_alias is not None and "reason" in record:
                record["reason"] = str(record["reason"]).replace(*self.path_alias)
            self.failures.write({"sample_id": sample_id, "line": line_no, **record, "time": now()})
            self.summary.add_failure(line_no, sample_id, record)
            self._stop_rules(line_no, record)
        with contextlib.suppress(Exception):
            self.count("failed")

    def _stop_rules(self, line_no, record: dict) -> None:
        status = record.get("status")
        why = safe_text(str(record.get("reason", "")), 240)
        if status in STOP_STATUSES:
            self.stop_with(
                f"the server answered {status} on line {line_no} ({why}): every other sample would be refused too. "
                f"The labeler sends the key of ${API_KEY_ENV} or --api-key-file; fix it and rerun (a rerun resumes)"
            )
        elif record.get("kind") == "connection":
            self.connection_failures += 1
            limit = self.options.max_consecutive_failures
            if self.connection_failures >= limit:
                self.stop_with(
                    f"{self.connection_failures} connection failures in a row (--max-consecutive-failures {limit});"
                    f" the last, on line {line_no}: {why}. Check the servers and rerun (a rerun resumes)"
                )
        elif status is not None:  # a server answered
            self.connection_failures = 0

    def stop_with(self, why: str) -> None:
        if self.summary.stopped is None:
            self.summary.stopped = why
        self.stop.set()


def _prepare_folder(out_dir: Path, options: LabelOptions, geo_origin, summary: LabelSummary) -> None:
    """Under the lock: temp files removed, --overwrite applied, then the frame check (one frame per folder)."""
    summary.temp_removed = remove_temp_files(out_dir)
    if options.overwrite:
        summary.overwritten = clear_folder(out_dir)
        return
    frame = folder_frame(out_dir)
    relabel = "label into a new folder, or pass --overwrite to relabel this one"
    if frame == "mixed":
        raise LabelUsageError(f"--out {out_dir} already mixes ego-frame and WGS 84 labels; {relabel}")
    if frame is not None and frame != options.crs:
        raise LabelUsageError(
            f"--out {out_dir} holds labels in {FRAME_WORDS[frame]}, but this run asks for --crs {options.crs} "
            f"({FRAME_WORDS[options.crs]}); resuming would mix frames in one folder: {relabel}"
        )
    contract = folder_contract(out_dir)
    if contract is not None and contract < ANSWER_CONTRACT:
        raise LabelUsageError(
            f"--out {out_dir} holds labels written before answers had one element per query (answer contract "
            f"{contract}: a query could appear twice, under two categories; this run writes contract "
            f"{ANSWER_CONTRACT}); resuming would mix the two in one folder: {relabel}"
        )
    if frame == WGS84 and geo_origin is not None:
        held = folder_origin(out_dir)
        if held is not None and (abs(held[0] - geo_origin.lat) > 1e-9 or abs(held[1] - geo_origin.lon) > 1e-9):
            raise LabelUsageError(
                f"--out {out_dir} holds WGS 84 labels about the map origin {held[0]:.9g},{held[1]:.9g}, not "
                f"{geo_origin.lat:.9g},{geo_origin.lon:.9g} as --location/--origin asks: {relabel}"
            )


@contextlib.contextmanager
def open_label_run(out_dir: Path | str, options: LabelOptions, *, progress: Progress | None = None, stop=None):
    """The output folder for one run: validated and created, locked, prepared (`_prepare_folder`), its index
    loaded and its index/failures files open; yields the LabelRun. LabelUsageError (exit 2) for a folder that
    cannot be used: not a folder, locked by another run, in another frame than `options.crs`."""
    import threading

    options.validate()
    geo_origin = options.geo_origin()
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise LabelUsageError(f"--out {out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    out_dir = out_dir.resolve()
    run = LabelRun(out_dir, options, progress=progress, stop=stop or threading.Event(), geo_origin=geo_origin)
    t0 = time.monotonic()
    try:
        with folder_lock(out_dir):
            _prepare_folder(out_dir, options, geo_origin, run.summary)
            run.indexed = load_index(out_dir / INDEX_NAME)
            run.index = JsonlAppender(out_dir / INDEX_NAME, "a")
            try:
                run.failures = JsonlAppender(out_dir / FAILURES_NAME, "w", strict=False)
                try:
                    yield run
                finally:
                    run.failures.close()
            finally:
                run.index.close()
                run.summary.seconds = time.monotonic() - t0
                if progress is not None:
                    progress.finish()
    except LabelFolderError as e:
        raise LabelUsageError(str(e)) from None


# --- the command line both engines share -----------------------------------------------------------------------
def read_api_key_file(path: Path) -> str:
    """The key in `path`: its first line that is not empty or a '#' comment, stripped. LabelUsageError naming the
    file (never the key) when it cannot be read, holds no key, or the key has whitespace or control characters."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read(1 << 16)
    except (OSError, UnicodeDecodeError) as e:
        raise LabelUsageError(f"--api-key-file {path}: cannot read it: {getattr(e, 'strerror', None) or e}") from None
    for n, line in enumerate(text.splitlines(), 1):
        key = line.strip()
        if not key or key.startswith("#"):
            continue
        if any(c.isspace() or not c.isprintable() for c in key):
            raise LabelUsageError(f"--api-key-file {path} line {n}: the key has whitespace or control characters")
        return key
    raise LabelUsageError(f"--api-key-file {path}: no key in it (only empty or '#' lines)")


# A key on the command line is visible to every local user in the process list: `--api-key` only refuses (as
# `scalablemap serve` does for its key flags); the key comes from the environment or a file.
REFUSED_KEY_MESSAGE = (
    "{flag} is not accepted: a key on the command line is visible in the process list; "
    f"set {API_KEY_ENV} in the environment or pass --api-key-file FILE"
)


def resolve_api_key(args: argparse.Namespace, environ=os.environ) -> str | None:
    """--api-key-file, else $SCALABLEMAP_API_KEY, else None; LabelUsageError for --api-key (refused)."""
    refused = getattr(args, "refused_key_flag", None)
    if refused:
        raise LabelUsageError(REFUSED_KEY_MESSAGE.format(flag=refused))
    if getattr(args, "api_key_file", None) is not None:
        return read_api_key_file(args.api_key_file)
    return environ.get(API_KEY_ENV) or None


def near_miss_key_note(environ=os.environ) -> str | None:
    """A sentence when $SCALABLEMAP_API_KEY is unset but a variable with a close name is set (the server's
    SCALABLEMAP_API_KEYS, a typo): the labeler would send no key without a word. None otherwise."""
    if environ.get(API_KEY_ENV):
        return None
    names = [n for n in environ if n != API_KEY_ENV and environ.get(n)]
    close = difflib.get_close_matches(API_KEY_ENV, names, n=3, cutoff=0.8)
    if not close:
        return None
    return (
        f"note: {', '.join(close)} {'is' if len(close) == 1 else 'are'} set but {API_KEY_ENV} is not; the labeler "
        f"reads only {API_KEY_ENV} (or --api-key-file), so no key is sent"
        + (" (SCALABLEMAP_API_KEYS is the server's list of keys)" if "SCALABLEMAP_API_KEYS" in close else "")
    )


class _RefuseKey(argparse.Action):
    """Records which refused flag was given and drops its value (the key is kept nowhere)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, option_string)


def _add_source_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--engine",
        choices=("http", "ray"),
        default="http",
        help="http: concurrent requests to running services (default); ray: a Ray Data job, the model in "
        "Ray actors or, with --server, actors calling services (the [ray] extra; see docs/fleet.md)",
    )
    parser.add_argument(  # a URI must stay a string (Path would fold 's3://' into 's3:/')
        "--manifest",
        required=True,
        help="manifest.jsonl (ground truth is ignored); with --engine ray also a URI pyarrow reads (s3://, gs://, "
        "hdfs://, file://)",
    )
    parser.add_argument(
        "--server",
        action="append",
        metavar="URL",
        help="server base URL; repeat for several (round robin with failover). Needed with --engine http; with "
        "--engine ray the model actors call these services instead of loading the model",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="relabel the folder from scratch: its earlier sample files, index and failures are removed first "
        "(without it a rerun resumes, and a folder in another frame than --crs is refused)",
    )


def _add_request_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--concurrency",
        type=int,
        default=DEFAULT_CONCURRENCY,
        help="requests in flight (with --engine ray and --server: per model actor; default 8)",
    )
    parser.add_argument(
        "--api-key-file",
        type=Path,
        metavar="FILE",
        default=None,
        help="file holding the bearer key (its first line that is not empty or a '#' comment); default: "
        f"${API_KEY_ENV}",
    )
    parser.add_argument("--api-key", dest="refused_key_flag", nargs="?", action=_RefuseKey, help=argparse.SUPPRESS)
    parser.add_argument(
        "--retries", type=int, default=DEFAULT_RETRIES, help="retries per sample after the first try (default 5)"
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT,
        help=f"per-try timeout in seconds (default {DEFAULT_TIMEOUT:g})",
    )
    parser.add_argument("--score-threshold", type=float, default=None, help="server-side score filter")
    parser.add_argument("--max-elements", type=int, default=None, help="server-side cap on elements per sample")
    parser.add_argument(
        "--traceparent",
        default=None,
        metavar="TP",
        help=f"W3C traceparent every request carries (the servers' spans join that trace); default: "
        f"${TRACEPARENT_ENV}, else the current OpenTelemetry context when opentelemetry-api is installed",
    )
    parser.add_argument(
        "--tracestate", default=None, metavar="TS", help=f"W3C tracestate sent with it (default: ${TRACESTATE_ENV})"
    )
    parser.add_argument(
        "--max-consecutive-failures",
        type=int,
        default=DEFAULT_MAX_CONSECUTIVE_FAILURES,
        metavar="N",
        help="stop after N connection failures in a row, whatever the server (default 10; a 401 or 403 stops at "
        "once); a rerun resumes",
    )


def _add_input_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--max-image-bytes",
        type=int,
        default=DEFAULT_MAX_IMAGE_BYTES,
        metavar="N",
        help=f"largest image file read, in bytes (default {DEFAULT_MAX_IMAGE_BYTES}, the service's per-image limit);"
        " a larger file, or one that is not a regular file (FIFO, device, folder), is a failure of its sample",
    )
    parser.add_argument(
        "--allow-outside-paths",
        action="store_true",
        help="accept absolute image paths and paths that lead ('..', symlinks) outside the manifest's folder"
        " (refused by default: such a line is a failure)",
    )
    parser.add_argument(
        "--full-resolution",
        action="store_true",
        help="upload the image files as they are (default: light uploads, each image downscaled to the served "
        "model's input size with its intrinsics scaled to match)",
    )


def _add_frame_arguments(parser: argparse.ArgumentParser) -> None:
    from scalablemap.geo import NUSCENES_ORIGINS

    parser.add_argument(
        "--crs",
        choices=[EGO, WGS84],
        default=EGO,
        help="output frame: ego (default; x forward, y left, metres) or wgs84 (RFC 7946 [lon, lat] degrees, from "
        "each sample's ego_pose and --location / --origin; needs the [geo] extra). One folder holds one frame",
    )
    parser.add_argument(
        "--location",
        choices=sorted(NUSCENES_ORIGINS),
        default=None,
        help="with --crs wgs84: the nuScenes map whose devkit reference origin the global frame starts at",
    )
    parser.add_argument(
        "--origin",
        default=None,
        metavar="LAT,LON",
        help="with --crs wgs84: the WGS 84 latitude,longitude (degrees) of the global frame's origin",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar (the summary is still printed)")


def add_label_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments both engines take, `--engine` among them (`scalablemap label` has one parser: the Ray
    engine adds its own options to it, `scalablemap.fleet.cli`)."""
    _add_source_arguments(parser)
    _add_request_arguments(parser)
    _add_input_arguments(parser)
    _add_frame_arguments(parser)


def options_from_args(args: argparse.Namespace, environ=os.environ) -> LabelOptions:
    """The LabelOptions of parsed arguments, validated; LabelUsageError naming the option otherwise."""
    from scalablemap.geo import GeoError, parse_origin

    api_key = resolve_api_key(args, environ)
    origin = None
    if args.origin is not None:
        try:
            origin = parse_origin(args.origin)
        except GeoError as e:
            raise LabelUsageError(f"--origin: {e.message}") from None
    options = LabelOptions(
        concurrency=args.concurrency,
        api_key=api_key,
        retries=args.retries,
        timeout=args.timeout,
        score_threshold=args.score_threshold,
        max_elements=args.max_elements,
        max_image_bytes=args.max_image_bytes,
        allow_outside_paths=args.allow_outside_paths,
        light_uploads=not args.full_resolution,
        crs=args.crs,
        location=args.location,
        origin=origin,
        overwrite=args.overwrite,
        max_consecutive_failures=args.max_consecutive_failures,
        **_trace_options(args, environ),
    )
    options.validate()
    return options


def _trace_options(args: argparse.Namespace, environ) -> dict:
    """--traceparent/--tracestate, else $TRACEPARENT/$TRACESTATE (the OpenTelemetry environment carrier)."""
    parent = getattr(args, "traceparent", None)
    state = getattr(args, "tracestate", None)
    if parent is None:  # the environment's pair, the flag's tracestate over the environment's
        parent = environ.get(TRACEPARENT_ENV) or None
        if parent is not None and state is None:
            state = environ.get(TRACESTATE_ENV) or None
    return {"traceparent": parent, "tracestate": state}


def stop_on_signal(stop, sig: int, what: str) -> None:
    """The labelers' SIGINT/SIGTERM rule. First: say `what` happens now (e.g. "finishing the samples in flight")
    and set `stop`. Second: exit at once (status 130; temp files are cleaned up by the next run)."""
    import signal

    if stop.is_set():
        os._exit(130)
    print(f"\nscalablemap label: {signal.Signals(sig).name}: {what} (again to abort)", file=sys.stderr)
    stop.set()


def run_label_command(args: argparse.Namespace, label: Callable[[LabelOptions, Progress], LabelSummary]) -> int:
    """A label command from parsed arguments to exit status: options (usage errors: one sentence, exit 2), a
    near-miss key variable pointed out, `label(options, progress)` run, its summary printed; 0 only when every
    sample is labelled, 1 when some failed, the run stopped early or the engine's job failed."""
    try:
        options = options_from_args(args)
    except LabelUsageError as e:
        return usage_error("label", str(e))
    if options.api_key is None and (note := near_miss_key_note()):
        print(f"scalablemap label: {note}", file=sys.stderr)
    progress = Progress(None, sys.stderr, enabled=not args.quiet)
    try:
        summary = label(options, progress)
    except LabelUsageError as e:
        return usage_error("label", str(e))
    except LabelJobError as e:
        print(error_line("label", str(e)), file=sys.stderr)
        return 1
    print(summary.text(Path(args.out).resolve()), file=sys.stderr)
    return 0 if summary.success else 1


__all__ = [
    "API_KEY_ENV",
    "DEFAULT_CONCURRENCY",
    "DEFAULT_MAX_CONSECUTIVE_FAILURES",
    "DEFAULT_RETRIES",
    "DEFAULT_TIMEOUT",
    "MAX_RECORD_TEXT",
    "STOP_STATUSES",
    "Job",
    "JsonlAppender",
    "LabelJobError",
    "LabelOptions",
    "LabelRun",
    "LabelSummary",
    "LabelUsageError",
    "Progress",
    "add_label_arguments",
    "failure_kind",
    "jsonable",
    "near_miss_key_note",
    "now",
    "open_label_run",
    "options_from_args",
    "options_with",
    "read_api_key_file",
    "reason",
    "resolve_api_key",
    "resolve_sample_images",
    "run_label_command",
    "safe_str",
    "safe_text",
    "stop_on_signal",
    "type_name",
]
