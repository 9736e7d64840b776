"""`scalablemap label`: label a dataset manifest through one or more servers, resumably, exactly once per sample.

    scalablemap label --manifest data/manifest.jsonl --server http://gpu-a:8000 --server http://gpu-b:8000 \\
        --out labels/ [--concurrency 8] [--api-key-file FILE] [--retries 5] [--timeout 60] \\
        [--max-image-bytes 16777216] [--allow-outside-paths] [--full-resolution] \\
        [--crs wgs84 (--location boston-seaport | --origin LAT,LON)] [--overwrite] [--max-consecutive-failures 10]

Output folder (every coordinate in the nuScenes ego frame: x forward, y left, z up, metres, origin rear axle;
with `--crs wgs84`, WGS 84 longitude/latitude instead):
- `<name>.geojson`: one FeatureCollection per sample (the service's GeoJSON profile, with `frame` and
  `sample_id`), written atomically (temp file in the folder, fsync, os.replace). `<name>` is `safe_name(sample_id)`.
  With `--crs wgs84` it is RFC 7946 GeoJSON in [lon, lat] degrees (`scalablemap.formats.geojson.to_wgs84`, the
  `[geo]` extra), converted with the sample's `ego_pose` and the map origin (`--location`, a nuScenes map, or
  `--origin`); a sample without an `ego_pose` is then a failure (field `ego_pose`). One folder holds one frame:
  resuming a folder in another frame (or, for WGS 84, about another map origin) is refused, naming the folder's frame;
  label into a new folder, or pass `--overwrite` to relabel it from scratch (its sample files, index and
  failures are removed first). The summary names the frame the run wrote.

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

No line or image stops the run: every one is a failure record and the run goes on, and the summary groups the
failures by kind with the first reason of each. Two things stop it early, with a sentence, exit status 1 and
nothing lost (a rerun resumes): a 401 or 403 (the key is refused: every other sample would be too), and
`--max-consecutive-failures` (default 10) connection failures in a row, whatever the server. When
$SCALABLEMAP_API_KEY is unset but a close name is set (the server's SCALABLEMAP_API_KEYS), the labeler says so. A bad line (invalid UTF-8 or
JSON, a lone surrogate, a line over the manifest reader's length limit, a schema error, a sample id repeated from
an earlier line) is recorded with its line number and field. Image paths are relative to the manifest's folder; an
absolute path, or one that resolves (`..`, symlinks) outside that folder, is refused unless `--allow-outside-paths`
is given. An image is read only if it is a regular file (a FIFO, a device such as /dev/zero, a folder or a socket
is refused without blocking) of at most `--max-image-bytes` (default 16 MiB, the service's per-image limit; never
more than that plus one byte is read).

Resuming: the existence of `<name>.geojson` is the source of truth. A rerun removes leftover temp files, skips
finished samples, adds the index line of a sample whose file was written just before a crash, and never writes a
sample or an index line twice. One run per folder at a time (a lock file). Exit status 0 only if every sample of
the manifest is labelled, 1 otherwise, 2 on usage errors (a sentence naming the option, no traceback).

What both engines share (the options, the folder, the walk over the manifest, the summary) is
`scalablemap.labeling`; this module is the asyncio HTTP loop.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import time
from collections.abc import Sequence
from pathlib import Path

from scalablemap.client._async import AsyncMapClient
from scalablemap.client._base import read_image_file
from scalablemap.client._errors import APIConnectionError, APIStatusError, InvalidInputError, MapClientError
from scalablemap.formats.manifest import ManifestError, count_manifest_lines
from scalablemap.labelfolder import FAILURES_NAME, INDEX_NAME, output_path
from scalablemap.labeling import (
    Job,
    LabelOptions,
    LabelRun,
    LabelSummary,
    LabelUsageError,
    Progress,
    add_label_arguments,
    open_label_run,
    options_with,
    reason,
    resolve_sample_images,
    run_label_command,
    safe_str,
    stop_on_signal,
)


def failure_record(exc: BaseException) -> dict:
    """The failure record of an exception of a prediction (`scalablemap.labeling.reason`, plus the HTTP status
    and the server's field errors of an APIStatusError, and `kind` "connection" for a connection failure or a
    timeout, which the stop rule counts); never raises. The Ray engine's stages use it too."""
    doc = reason(exc)
    with contextlib.suppress(Exception):
        if isinstance(exc, APIStatusError):
            doc["status"] = exc.status_code
            if exc.errors:
                doc["errors"] = exc.errors
        if isinstance(exc, APIConnectionError):
            doc["kind"] = "connection"
    return doc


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
            msg = safe_str(e).removeprefix("image: ")
            raise ManifestError(manifest, line_no, f"images.{cam}", msg) from None
    return out


class _HttpLoop:
    """The asyncio engine: one producer walks the manifest (`LabelRun.jobs`), `concurrency` workers read each
    job's images in a thread, send it through the client and write its file."""

    def __init__(self, run: LabelRun, client: AsyncMapClient, manifest: Path):
        self.run = run
        self.client = client
        self.manifest = manifest
        self.root = manifest.resolve().parent
        self.options = run.options

    def resolve(self, sample, line_no: int) -> dict[str, Path]:
        allow = self.options.allow_outside_paths
        return resolve_sample_images(
            sample.images, self.root, allow_outside=allow, manifest=self.manifest, line_no=line_no
        )

    async def go(self) -> None:
        queue: asyncio.Queue = asyncio.Queue(maxsize=2 * self.options.concurrency)
        workers = [asyncio.create_task(self.work(queue)) for _ in range(self.options.concurrency)]
        try:
            try:
                for job in self.run.jobs(self.manifest, self.resolve):
                    if job is None:
                        await asyncio.sleep(0)  # let workers run during long runs of skipped lines
                    else:
                        await queue.put(job)
            finally:
                for _ in workers:
                    await queue.put(None)
                await asyncio.gather(*workers)
            if self.run.stop.is_set():
                self.run.summary.interrupted = True
        finally:
            for w in workers:
                w.cancel()

    async def work(self, queue: asyncio.Queue) -> None:
        while True:
            job = await queue.get()
            try:
                if job is None:
                    return
                if self.run.stop.is_set():
                    self.run.summary.interrupted = True
                    continue
                await self.handle(job)
            finally:
                queue.task_done()

    async def handle(self, job: Job) -> None:
        t = time.perf_counter()
        opts = self.options
        try:
            images = await asyncio.to_thread(
                read_sample_images, job.images, opts.max_image_bytes, manifest=self.manifest, line_no=job.line_no
            )
            pred = await self.client.predict(
                images,
                job.calibration,
                sample_id=job.sample_id,
                score_threshold=opts.score_threshold,
                max_elements=opts.max_elements,
                traceparent=opts.traceparent,
                tracestate=opts.tracestate,
            )
            await asyncio.to_thread(self.run.write_output, job, pred.to_geojson())
        except Exception as e:
            self.run.fail(job.line_no, job.sample_id, failure_record(e))
            return
        ms = round((time.perf_counter() - t) * 1000.0, 1)
        self.run.record_ok(job, server=pred.server, ms=ms, request_id=pred.request_id, elements=len(pred.elements))


async def label_manifest(
    manifest: Path,
    servers: Sequence[str],
    out_dir: Path,
    options: LabelOptions | None = None,
    *,
    progress: Progress | None = None,
    client: AsyncMapClient | None = None,
    stop: asyncio.Event | None = None,
    **changes,
) -> LabelSummary:
    """Label every sample of `manifest` into `out_dir` (see the module docstring) with `options`
    (`scalablemap.labeling.LabelOptions`; keyword arguments change single fields: `crs="wgs84"`, `retries=0`).
    `client` overrides the one built from `servers` (tests pass a transport this way; it keeps its own light
    upload setting); setting `stop` ends the run after the in-flight samples."""
    options = options_with(options, **changes)
    options.validate()
    manifest = Path(manifest)
    if not manifest.is_file():
        raise LabelUsageError(f"--manifest {manifest} does not exist or is not a file")
    own_client = client is None
    if client is None:  # before the output folder: a bad --server raises here and leaves nothing open
        try:
            client = AsyncMapClient(
                list(servers),
                api_key=options.api_key,
                timeout=options.timeout,
                max_retries=options.retries,
                light_uploads=options.light_uploads,
            )
        except InvalidInputError as e:
            raise LabelUsageError(f"--server: {e}") from None
    try:
        with open_label_run(out_dir, options, progress=progress, stop=stop or asyncio.Event()) as run:
            run.set_total(await asyncio.to_thread(count_manifest_lines, manifest))
            await _HttpLoop(run, client, manifest).go()
    finally:
        if own_client:
            await client.aclose()
    return run.summary


# --- CLI -----------------------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Label a dataset manifest through one or more ScalableMap servers: one GeoJSON per sample (ego frame: "
        "x forward, y left, z up, metres, or --crs wgs84) written atomically, an index.jsonl, a failures.jsonl; "
        "resumable."
    )
    add_label_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """`scalablemap label` with --engine http (the parser also holds the Ray engine's options)."""

    def label(options: LabelOptions, progress: Progress) -> LabelSummary:
        if not args.server:
            raise LabelUsageError("--server URL is needed with --engine http (the default); or use --engine ray")

        async def go() -> LabelSummary:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.add_signal_handler(sig, stop_on_signal, stop, sig, "finishing the samples in flight")
            return await label_manifest(args.manifest, args.server, args.out, options, progress=progress, stop=stop)

        try:
            return asyncio.run(go())
        except MapClientError as e:  # a bad --server URL
            raise LabelUsageError(str(e)) from None

    return run_label_command(args, label)


__all__ = [
    "FAILURES_NAME",
    "INDEX_NAME",
    "add_arguments",
    "failure_record",
    "label_manifest",
    "main",
    "output_path",
    "read_sample_images",
]
