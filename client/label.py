"""`scalablemap label`: label a dataset manifest through one or more servers, resumably, exactly once per sample.

    scalablemap label --manifest data/manifest.jsonl --server http://gpu-a:8000 --server http://gpu-b:8000 \\
        --out labels/ [--concurrency 8] [--api-key-file FILE] [--retries 5] [--timeout 60] \\
        [--max-image-bytes 16777216] [--allow-outside-paths] [--full-resolution] \\
        [--crs wgs84 (--location boston-seaport | --origin LAT,LON)]

Output folder (every coordinate in the nuScenes ego frame: x forward, y left, z up, metres, origin rear axle;
with `--crs wgs84`, WGS 84 longitude/latitude instead):
- `<name>.geojson`: one FeatureCollection per sample (the service's GeoJSON profile, with `frame` and
  `sample_id`), written atomically (temp file in the folder, fsync, os.replace). `<name>` is `safe_name(sample_id)`.
  With `--crs wgs84` it is RFC 7946 GeoJSON in [lon, lat] degrees (`scalablemap.geo.to_wgs84`, the `[geo]` extra),
  converted with the sample's `ego_pose` and the map origin (`--location`, a nuScenes map, or `--origin`); a
  sample without an `ego_pose` is then a failure (field `ego_pose`). Don't mix frames in one folder: resuming
  skips finished samples whatever their frame (the index line says `crs`).

Uploads are light by default: each image is downscaled by the client to the served model's input size (asked once
from GET /v1/model) and its intrinsics scaled to match (docs/geo-and-uploads.md); `--full-resolution` sends the
files as they are. The API key comes from $SCALABLEMAP_API_KEY or `--api-key-file`; `--api-key K` is refused (a
key on the command line is visible in the process list).
- `index.jsonl`: one line per finished sample: sample_id, file, status ("ok"), server, ms, request_id, elements.
  Appended and flushed per line; a line cut short by a crash is dropped at the next start.
- `failures.jsonl`: the lines and samples that failed in the latest run (sample_id, line, error, reason, field,
  ...), one JSON object per line. Writing it never fails on what it is given: text that is not valid Unicode (a
  lone surrogate in a sample id) is stored escaped (`\\ud800` as the six characters), long text is cut to
  `MAX_RECORD_TEXT` characters, values that are not JSON are stored as their (capped) repr.

No line or image stops the run: every one is a failure record and the run goes on. A bad line (invalid UTF-8 or
JSON, a lone surrogate, a line over the manifest reader's length limit, a schema error, a sample id repeated from
an earlier line) is recorded with its line number and field. Image paths are relative to the manifest's folder; an
absolute path, or one that resolves (`..`, symlinks) outside that folder, is refused unless `--allow-outside-paths`
is given. An image is read only if it is a regular file (a FIFO, a device such as /dev/zero, a folder or a socket
is refused without blocking) of at most `--max-image-bytes` (default 16 MiB, the service's per-image limit; never
more than that plus one byte is read).

Resuming: the existence of `<name>.geojson` is the source of truth. A rerun removes leftover temp files, skips
finished samples, adds the index line of a sample whose file was written just before a crash, and never writes a
sample or an index line twice. One run per folder at a time (a lock file). Exit status 0 only if every sample of
the manifest is labelled, 1 otherwise, 2 on usage errors.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import re
import signal
import sys
import time
import unicodedata
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TextIO

from scalablemap.client import _constants as C
from scalablemap.client._async import AsyncMapClient
from scalablemap.client._base import read_image_file
from scalablemap.client._errors import APIStatusError, InvalidInputError, MapClientError
from scalablemap.formats.manifest import ManifestError, count_manifest_lines, iter_manifest_lines
from scalablemap.geo import NUSCENES_ORIGINS

API_KEY_ENV = "SCALABLEMAP_API_KEY"
# A key on the command line is visible to every local user in the process list: `--api-key` only refuses (as
# `scalablemap serve` does for its key flags); the key comes from the environment or a file.
_REFUSED_KEY_MESSAGE = (
    "{flag} is not accepted: a key on the command line is visible in the process list; "
    f"set {API_KEY_ENV} in the environment or pass --api-key-file FILE"
)


class _RefuseKey(argparse.Action):
    """Records which refused flag was given and drops its value (the key is kept nowhere)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, option_string)


INDEX_NAME = "index.jsonl"
FAILURES_NAME = "failures.jsonl"
LOCK_NAME = ".label.lock"
SUFFIX = ".geojson"
_TMP_RE = re.compile(r"^\..+\.tmp$")
DEFAULT_MAX_IMAGE_BYTES = 16 * 1024 * 1024  # the service's default per-image limit (ServiceSettings.max_image_bytes)
MAX_RECORD_TEXT = 4000  # characters of one text value in a failures.jsonl record

# --- file names ----------------------------------------------------------------------------------------------------
_SAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]+")
_WINDOWS_RESERVED = {
    "CON",
    "PRN",
    "AUX",
    "NUL",
    "CONIN$",
    "CONOUT$",
    *(f"COM{i}" for i in range(10)),
    *(f"LPT{i}" for i in range(10)),
}
_MAX_STEM = 120
_HASH_SEP = "~"  # never produced by the sanitiser, so a name with it always carries a hash


def safe_name(sample_id: str) -> str:
    """A file stem for a sample id that cannot escape the output folder and stays readable.

    Keeps [A-Za-z0-9._-]; accents are dropped; everything else (path separators, '..' runs, control characters,
    spaces, non-ASCII) becomes '_'; no leading '.' or '-', no Windows reserved names, at most 120 characters. When this changed the
    id, or the id has upper-case letters (case-insensitive file systems), `~` + 12 hex digits of the id's sha256
    are appended, so distinct ids give distinct names (ids that need no change have no '~').
    """
    if not isinstance(sample_id, str) or not sample_id:
        raise ValueError("sample_id must be a non-empty string")
    norm = unicodedata.normalize("NFKD", sample_id)
    norm = "".join(c for c in norm if not unicodedata.combining(c))  # é -> e: keep it readable
    stem = _SAFE_CHARS.sub("_", norm)
    stem = re.sub(r"\.{2,}", "_", stem)  # no '..' anywhere
    stem = stem.lstrip(".-_") or "sample"
    stem = stem.rstrip(". ") or "sample"
    if stem.split(".")[0].upper() in _WINDOWS_RESERVED:
        stem = "_" + stem
    stem = stem[:_MAX_STEM]
    if stem != sample_id or any(c.isupper() for c in sample_id):
        stem += _HASH_SEP + hashlib.sha256(sample_id.encode("utf-8", "surrogatepass")).hexdigest()[:12]
    return stem


def output_path(out_dir: Path, sample_id: str) -> Path:
    p = out_dir / (safe_name(sample_id) + SUFFIX)
    assert p.parent == out_dir  # guaranteed by safe_name; cheap belt and braces
    return p


# --- files -------------------------------------------------------------------------------------------------------
def write_atomic(path: Path, data: bytes, *, fsync_dir: bool = True) -> None:
    """Write `data` to `path` atomically: a temp file in the same folder, fsync, os.replace (, fsync the folder)."""
    tmp = path.parent / f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if fsync_dir and hasattr(os, "O_DIRECTORY"):
        dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def remove_temp_files(out_dir: Path) -> int:
    """Delete temp files left by an interrupted run (`.<name>.<pid>.<rand>.tmp`). Returns how many."""
    n = 0
    for entry in os.scandir(out_dir):
        if entry.is_file(follow_symlinks=False) and _TMP_RE.match(entry.name):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                n += 1
    return n


def load_index(path: Path) -> set[str]:
    """Sample ids with an 'ok' line in the index. A last line without its newline (a crash mid-write) is cut off
    the file first; other unparseable lines are ignored."""
    if not path.exists():
        return set()
    with path.open("rb+") as f:
        data = f.read()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            f.truncate(cut)
            data = data[:cut]
    done: set[str] = set()
    for raw in data.splitlines():
        try:
            doc = json.loads(raw)
        except ValueError:
            continue
        if isinstance(doc, dict) and doc.get("status") == "ok" and isinstance(doc.get("sample_id"), str):
            done.add(doc["sample_id"])
    return done


def _safe_str(value: object) -> str:
    """str(value), or a stand-in when its __str__ raises (or returns something that is not a str)."""
    try:
        text = value if isinstance(value, str) else str(value)
        if not isinstance(text, str):
            raise TypeError
        return text
    except Exception:
        return f"<{_type_name(value)} whose str() failed>"


def _type_name(value: object) -> str:
    try:
        return str(type(value).__name__)
    except Exception:  # pragma: no cover - a metaclass with a hostile __name__
        return "object"


def _safe_text(value: str, cap: int = MAX_RECORD_TEXT) -> str:
    """Valid Unicode of at most about `cap` characters: lone surrogates become backslash escapes."""
    more = len(value) - cap
    if more > 0:
        value = value[:cap]
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        value = value.encode("utf-8", "backslashreplace").decode("utf-8")
    return value + (f"... ({more} more characters)" if more > 0 else "")


def _jsonable(value: object, depth: int = 0) -> object:
    """A copy of `value` that json.dumps(allow_nan=False) writes and UTF-8 encodes whatever `value` was: valid
    text of bounded length, at most 50 items per container and 4 levels, finite numbers, other values as text."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int):
        return int(value) if -(2**63) <= value < 2**63 else f"<int of {value.bit_length()} bits>"
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else _safe_str(value)
    if isinstance(value, str):
        return _safe_text(value)
    if isinstance(value, dict) and depth < 4:
        out = {}
        for k, v in list(value.items())[:50]:
            key = k if isinstance(k, str) else _safe_str(k)
            out[_safe_text(key, 200)] = _jsonable(v, depth + 1)
        return out
    if isinstance(value, (list, tuple)) and depth < 4:
        return [_jsonable(v, depth + 1) for v in list(value)[:50]]
    return _safe_text(_safe_str(value))


class _JsonlAppender:
    """One JSON object per line, flushed per line. With `strict=False` (failures.jsonl) `write` never raises: the
    record is made JSON-safe first (`_jsonable`), and a record that still cannot be written is reported once on
    stderr and counted in `lost`."""

    def __init__(self, path: Path, mode: str = "a", *, strict: bool = True):
        self._f = path.open(mode, encoding="utf-8", errors="backslashreplace")
        self._strict = strict
        self.lost = 0

    def write(self, doc: dict) -> None:
        if self._strict:
            self._f.write(json.dumps(doc, ensure_ascii=False, separators=(",", ":")) + "\n")
            self._f.flush()
            return
        try:
            try:
                line = json.dumps(_jsonable(doc), ensure_ascii=False, allow_nan=False, separators=(",", ":"))
            except Exception:
                line = json.dumps({"error": "UnwritableRecord", "reason": "this failure record could not be written"})
            self._f.write(line + "\n")
            self._f.flush()
        except Exception as e:  # a full disk: keep labelling, say so once
            self.lost += 1
            if self.lost == 1:
                with contextlib.suppress(Exception):
                    print(f"scalablemap label: cannot write {self._f.name}: {_safe_str(e)}", file=sys.stderr)

    def close(self) -> None:
        self._f.close()


@contextlib.contextmanager
def _folder_lock(out_dir: Path):
    """An exclusive lock on the output folder for this run (released by the OS even on SIGKILL)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: no lock
        yield
        return
    f = (out_dir / LOCK_NAME).open("a")
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LabelUsageError(f"{out_dir} is being labelled by another process (lock {LOCK_NAME})") from None
        yield
    finally:
        f.close()


class LabelUsageError(Exception):
    """Bad arguments or an unusable output folder (exit status 2)."""


# --- progress ------------------------------------------------------------------------------------------------------
def _fmt_eta(seconds: float | None) -> str:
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
            eta = _fmt_eta(left / rate if rate > 0 else (0.0 if left == 0 else None))
            head = f"[{bar}] {seen}/{self.total} {frac * 100:5.1f}%"
        else:
            head, eta = f"{seen}", "--:--"
        return f"{head}  {rate:6.2f} samples/s  ETA {eta}  ok {c['ok']}  skipped {c['skipped']}  failed {c['failed']}"

    def maybe_draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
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


# --- the run -------------------------------------------------------------------------------------------------------
@dataclass
class LabelSummary:
    total: int = 0
    ok: int = 0
    skipped: int = 0
    failed: int = 0
    recovered: int = 0
    temp_removed: int = 0
    interrupted: bool = False
    seconds: float = 0.0
    by_server: Counter = field(default_factory=Counter)
    crs: str = "ego"

    @property
    def success(self) -> bool:
        return self.failed == 0 and not self.interrupted

    def text(self, out_dir: Path) -> str:
        rate = self.ok / self.seconds if self.seconds > 0 else 0.0
        lines = [
            f"labelled {self.ok}, skipped {self.skipped} (already done), failed {self.failed}"
            f" of {self.total} samples in {self.seconds:.1f} s ({rate:.2f} samples/s)"
            + ("; INTERRUPTED" if self.interrupted else ""),
        ]
        if self.by_server:
            lines.append("by server: " + ", ".join(f"{s} {n}" for s, n in sorted(self.by_server.items())))
        if self.recovered or self.temp_removed:
            lines.append(f"resume: {self.recovered} index lines recovered, {self.temp_removed} temp files removed")
        frame = "WGS 84 [lon, lat] degrees" if self.crs == "wgs84" else "ego frame: x forward, y left, metres"
        lines.append(f"output: {out_dir} ({frame}); index {out_dir / INDEX_NAME}")
        if self.failed:
            lines.append(f"failures: {out_dir / FAILURES_NAME}")
        return "\n".join(lines)


@dataclass(frozen=True)
class _Job:
    line_no: int
    sample_id: str
    path: Path
    images: dict
    calibration: object
    georef: object = None  # a scalablemap.geo.GeoReference with --crs wgs84


def _geo_origin(crs: str, location: str | None, origin: tuple[float, float] | None):
    """The map origin (`scalablemap.geo.MapOrigin`) for `crs` "wgs84", None for "ego"; LabelUsageError when the
    options do not fit or pyproj (the [geo] extra) is missing."""
    if crs not in ("ego", "wgs84"):
        raise LabelUsageError(f"--crs must be 'ego' or 'wgs84', got {crs!r}")
    if crs == "ego":
        if location is not None or origin is not None:
            raise LabelUsageError("--location and --origin need --crs wgs84")
        return None
    from scalablemap._extras import MissingDependency
    from scalablemap.geo import GeoError, MapOrigin, _require_pyproj

    try:
        _require_pyproj()
    except MissingDependency as e:
        raise LabelUsageError(str(e)) from None
    if (location is None) == (origin is None):
        raise LabelUsageError("--crs wgs84 needs exactly one of --location NAME (a nuScenes map) or --origin LAT,LON")
    try:
        if location is not None:
            return MapOrigin.nuscenes(location)
        return MapOrigin(float(origin[0]), float(origin[1]))
    except GeoError as e:
        raise LabelUsageError(f"--{'location' if location is not None else 'origin'}: {e.message}") from None


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _reason(exc: BaseException) -> dict:
    """error (the exception's type), reason (its text), field, status and errors where known; never raises."""
    doc: dict = {"error": _type_name(exc), "reason": _safe_str(exc)}
    try:
        if isinstance(exc, ManifestError) and exc.field:
            doc["field"] = exc.field
        if isinstance(exc, APIStatusError):
            doc["status"] = exc.status_code
            if exc.errors:
                doc["errors"] = exc.errors
    except Exception:
        pass
    return doc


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
        if p.is_absolute() and not allow_outside:
            raise ManifestError(
                manifest,
                line_no,
                where,
                f"absolute image path {shown} refused: paths are relative to the manifest's folder"
                " (--allow-outside-paths allows it)",
            )
        full = p if p.is_absolute() else root / p
        if not allow_outside:
            try:
                resolved = full.resolve()
            except (OSError, RuntimeError, ValueError) as e:  # a symlink loop, a name too long
                raise ManifestError(manifest, line_no, where, f"cannot resolve image path {shown}: {e}") from None
            if not resolved.is_relative_to(root):
                raise ManifestError(
                    manifest,
                    line_no,
                    where,
                    f"image path {shown} resolves to {resolved}, outside the manifest's folder {root}"
                    " (--allow-outside-paths allows it)",
                )
            full = resolved
        out[cam] = full
    return out


def read_sample_images(
    paths: dict[str, Path], max_bytes: int | None, *, manifest: Path | str = "<manifest>", line_no=None
) -> dict[str, bytes]:
    """camera -> the image file's bytes (`read_image_file`: regular files only, at most `max_bytes`); a file that
    cannot be read is a ManifestError naming the line and the field `images.<camera>`."""
    out: dict[str, bytes] = {}
    for cam, p in paths.items():
        try:
            out[cam] = read_image_file(p, max_bytes=max_bytes, name="image")
        except InvalidInputError as e:
            msg = _safe_str(e).removeprefix("image: ")
            raise ManifestError(manifest, line_no, f"images.{cam}", msg) from None
    return out


async def label_manifest(
    manifest: Path,
    servers: Sequence[str],
    out_dir: Path,
    *,
    concurrency: int = 8,
    api_key: str | None = None,
    retries: int = C.DEFAULT_MAX_RETRIES,
    timeout: float | None = C.DEFAULT_TIMEOUT,
    score_threshold: float | None = None,
    max_elements: int | None = None,
    progress: Progress | None = None,
    client: AsyncMapClient | None = None,
    stop: asyncio.Event | None = None,
    max_image_bytes: int | None = DEFAULT_MAX_IMAGE_BYTES,
    allow_outside_paths: bool = False,
    light_uploads: bool = True,
    crs: str = "ego",
    location: str | None = None,
    origin: tuple[float, float] | None = None,
) -> LabelSummary:
    """Label every sample of `manifest` into `out_dir` (see the module docstring). `client` overrides the one
    built from `servers` (tests pass a transport this way); setting `stop` ends the run after the in-flight
    samples. `max_image_bytes` caps each image file (None: no cap); `allow_outside_paths` lets image paths be
    absolute or lead outside the manifest's folder. `light_uploads`: downscale images to the served model's input
    size before upload (the client built here; a given `client` keeps its own setting). `crs` "wgs84" writes WGS 84
    GeoJSON with the map origin of a nuScenes `location` or `origin` (lat, lon) degrees."""
    manifest, out_dir = Path(manifest), Path(out_dir)
    geo_origin = _geo_origin(crs, location, origin)
    if concurrency < 1:
        raise LabelUsageError("--concurrency must be >= 1")
    if max_image_bytes is not None and max_image_bytes < 1:
        raise LabelUsageError("--max-image-bytes must be >= 1")
    if not manifest.is_file():
        raise LabelUsageError(f"manifest {manifest} does not exist or is not a file")
    if out_dir.exists() and not out_dir.is_dir():
        raise LabelUsageError(f"--out {out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    out_dir = out_dir.resolve()
    root = manifest.resolve().parent
    stop = stop or asyncio.Event()
    summary = LabelSummary(crs=crs)
    t0 = time.monotonic()
    with _folder_lock(out_dir):
        summary.temp_removed = remove_temp_files(out_dir)
        indexed = load_index(out_dir / INDEX_NAME)
        summary.total = await asyncio.to_thread(count_manifest_lines, manifest)
        if progress is not None:
            progress.total = summary.total
        own_client = client is None
        if client is None:  # before the output files: a bad --server raises here and leaves nothing open
            client = AsyncMapClient(
                list(servers), api_key=api_key, timeout=timeout, max_retries=retries, light_uploads=light_uploads
            )
        index = _JsonlAppender(out_dir / INDEX_NAME, "a")
        failures = _JsonlAppender(out_dir / FAILURES_NAME, "w", strict=False)
        queue: asyncio.Queue = asyncio.Queue(maxsize=2 * concurrency)
        first_line: dict[str, int] = {}  # sample id -> the line it was first seen on in this run

        def count(what: str) -> None:
            setattr(summary, what, getattr(summary, what) + 1)
            if progress is not None:
                progress.add(what)

        def fail(line_no: int, sample_id: str | None, exc: BaseException) -> None:
            """Record one failure; never raises (whatever the id or the exception)."""
            with contextlib.suppress(Exception):
                failures.write({"sample_id": sample_id, "line": line_no, **_reason(exc), "time": _now()})
            with contextlib.suppress(Exception):
                count("failed")

        async def produce() -> None:
            for k, ml in enumerate(iter_manifest_lines(manifest)):
                if stop.is_set():
                    break
                if k % 256 == 255:
                    await asyncio.sleep(0)  # let workers run during long runs of skipped lines
                if ml.error is not None:
                    fail(ml.line_no, ml.error.sample_id, ml.error)
                    continue
                try:
                    job = prepare(ml)
                except Exception as e:  # one line never ends the run
                    fail(ml.line_no, getattr(ml.sample, "sample_id", None), e)
                    continue
                if job is not None:
                    await queue.put(job)

        def prepare(ml) -> _Job | None:
            """The job of a valid line, or None when its sample is done already; raises on a repeated sample id
            and on image paths that are refused."""
            sample = ml.sample
            sid = sample.sample_id
            if sid in first_line:
                raise ManifestError(
                    manifest,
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
                return None
            georef = None
            if geo_origin is not None:  # before the request: a sample that cannot be converted costs no inference
                if sample.ego_pose is None:
                    raise ManifestError(
                        manifest, ml.line_no, "ego_pose", "--crs wgs84 needs the sample's ego_pose (ego -> global)", sid
                    )
                from scalablemap.geo import GeoReference

                georef = GeoReference(sample.ego_pose, geo_origin)
            images = resolve_sample_images(
                sample.images, root, allow_outside=allow_outside_paths, manifest=manifest, line_no=ml.line_no
            )
            return _Job(ml.line_no, sid, path, images, sample.calibration(), georef)

        async def work() -> None:
            while True:
                job = await queue.get()
                try:
                    if job is None:
                        return
                    if stop.is_set():
                        summary.interrupted = True
                        continue
                    await handle(job)
                finally:
                    queue.task_done()

        async def handle(job: _Job) -> None:
            t = time.perf_counter()
            try:
                images = await asyncio.to_thread(
                    read_sample_images, job.images, max_image_bytes, manifest=manifest, line_no=job.line_no
                )
                pred = await client.predict(
                    images,
                    job.calibration,
                    sample_id=job.sample_id,
                    score_threshold=score_threshold,
                    max_elements=max_elements,
                )
                doc = pred.to_geojson()
                if job.georef is not None:
                    from scalablemap.formats.geojson import to_wgs84

                    doc = to_wgs84(doc, job.georef)
                data = json.dumps(doc, ensure_ascii=False, allow_nan=False).encode("utf-8")
                await asyncio.to_thread(write_atomic, job.path, data)
            except Exception as e:
                fail(job.line_no, job.sample_id, e)
                return
            ms = round((time.perf_counter() - t) * 1000.0, 1)
            index.write(
                {
                    "sample_id": job.sample_id,
                    "file": job.path.name,
                    "status": "ok",
                    "server": pred.server,
                    "ms": ms,
                    "request_id": pred.request_id,
                    "elements": len(pred.elements),
                    "crs": crs,
                    "line": job.line_no,
                    "time": _now(),
                }
            )
            indexed.add(job.sample_id)
            summary.by_server[pred.server] += 1
            count("ok")

        workers = [asyncio.create_task(work()) for _ in range(concurrency)]
        try:
            try:
                await produce()
            finally:
                for _ in workers:
                    await queue.put(None)
                await asyncio.gather(*workers)
            if stop.is_set():
                summary.interrupted = True
        finally:
            for w in workers:
                w.cancel()
            index.close()
            failures.close()
            if own_client:
                await client.aclose()
            summary.seconds = time.monotonic() - t0
            if progress is not None:
                progress.finish()
    return summary


# --- CLI -----------------------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Label a dataset manifest through one or more ScalableMap servers: one GeoJSON per sample (ego frame: "
        "x forward, y left, z up, metres) written atomically, an index.jsonl, a failures.jsonl; resumable."
    )
    parser.add_argument("--manifest", required=True, type=Path, help="manifest.jsonl (ground truth is ignored)")
    parser.add_argument(
        "--server",
        required=True,
        action="append",
        metavar="URL",
        help="server base URL; repeat for several (round robin with failover)",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument("--concurrency", type=int, default=8, help="requests in flight (default 8)")
    parser.add_argument(
        "--api-key-file",
        type=Path,
        metavar="FILE",
        default=None,
        help="file holding the bearer key (its first line that is not empty or a '#' comment); default: "
        f"${API_KEY_ENV}",
    )
    parser.add_argument("--api-key", dest="refused_key_flag", nargs="?", action=_RefuseKey, help=argparse.SUPPRESS)
    parser.add_argument("--retries", type=int, default=5, help="retries per sample after the first try (default 5)")
    parser.add_argument(
        "--timeout",
        type=float,
        default=C.DEFAULT_TIMEOUT,
        help=f"per-try timeout in seconds (default {C.DEFAULT_TIMEOUT:g})",
    )
    parser.add_argument("--score-threshold", type=float, default=None, help="server-side score filter")
    parser.add_argument("--max-elements", type=int, default=None, help="server-side cap on elements per sample")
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
    parser.add_argument(
        "--crs",
        choices=["ego", "wgs84"],
        default="ego",
        help="output frame: ego (default; x forward, y left, metres) or wgs84 (RFC 7946 [lon, lat] degrees, from "
        "each sample's ego_pose and --location / --origin; needs the [geo] extra)",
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


def resolve_api_key(args: argparse.Namespace, environ=os.environ) -> str | None:
    """--api-key-file, else $SCALABLEMAP_API_KEY, else None; LabelUsageError for --api-key (refused)."""
    refused = getattr(args, "refused_key_flag", None)
    if refused:
        raise LabelUsageError(_REFUSED_KEY_MESSAGE.format(flag=refused))
    if getattr(args, "api_key_file", None) is not None:
        return read_api_key_file(args.api_key_file)
    return environ.get(API_KEY_ENV) or None


def main(args: argparse.Namespace) -> int:
    try:
        api_key = resolve_api_key(args)
        origin = None if args.origin is None else _parse_origin(args.origin)
    except LabelUsageError as e:
        print(f"scalablemap label: {e}", file=sys.stderr)
        return 2
    if args.retries < 0:
        print("scalablemap label: --retries must be >= 0", file=sys.stderr)
        return 2
    if args.timeout is not None and args.timeout <= 0:
        print("scalablemap label: --timeout must be > 0", file=sys.stderr)
        return 2
    if args.max_image_bytes < 1:
        print("scalablemap label: --max-image-bytes must be >= 1", file=sys.stderr)
        return 2
    progress = Progress(None, sys.stderr, enabled=not args.quiet)

    async def run() -> LabelSummary:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, _on_signal, stop, loop, sig)
        return await label_manifest(
            args.manifest,
            args.server,
            args.out,
            concurrency=args.concurrency,
            api_key=api_key,
            retries=args.retries,
            timeout=args.timeout,
            score_threshold=args.score_threshold,
            max_elements=args.max_elements,
            progress=progress,
            stop=stop,
            max_image_bytes=args.max_image_bytes,
            allow_outside_paths=args.allow_outside_paths,
            light_uploads=not args.full_resolution,
            crs=args.crs,
            location=args.location,
            origin=origin,
        )

    try:
        summary = asyncio.run(run())
    except (LabelUsageError, MapClientError) as e:
        print(f"scalablemap label: {e}", file=sys.stderr)
        return 2
    print(summary.text(Path(args.out).resolve()), file=sys.stderr)
    return 0 if summary.success else 1


def _parse_origin(text: str) -> tuple[float, float]:
    """--origin LAT,LON -> (lat, lon) degrees (range-checked by scalablemap.geo; no pyproj needed)."""
    from scalablemap.geo import GeoError, parse_origin

    try:
        return parse_origin(text)
    except GeoError as e:
        raise LabelUsageError(f"--origin: {e.message}") from None


def _on_signal(stop: asyncio.Event, loop: asyncio.AbstractEventLoop, sig: int) -> None:
    """First SIGINT/SIGTERM: finish the samples in flight, then stop. Second: exit at once (temp files are
    cleaned up by the next run)."""
    if stop.is_set():
        os._exit(130)
    print(
        f"\nscalablemap label: {signal.Signals(sig).name}: finishing the samples in flight (again to abort)",
        file=sys.stderr,
    )
    stop.set()


__all__ = [
    "DEFAULT_MAX_IMAGE_BYTES",
    "LabelSummary",
    "Progress",
    "add_arguments",
    "label_manifest",
    "load_index",
    "main",
    "output_path",
    "read_sample_images",
    "remove_temp_files",
    "resolve_sample_images",
    "safe_name",
    "write_atomic",
]
