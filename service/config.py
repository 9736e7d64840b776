"""Service settings: one pydantic-settings object, every field settable as SCALABLEMAP_<FIELD> (env) or by CLI.

List values (api_keys) take JSON (`["k1","k2"]`) or a comma-separated string. `api_keys_file` names a file of
keys, one per line (blank lines and lines starting with `#` ignored); its keys are added to `api_keys`. Keys are
never taken from argv (a process list shows argv to every local user).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from scalablemap.imaging import DEFAULT_MAX_IMAGE_BYTES, DEFAULT_MAX_IMAGE_PIXELS, DEFAULT_MAX_IMAGE_SIDE

from .cpu_share import ThreadPlan, thread_plan, usable_cores


def _key_problem(key: str) -> str | None:
    """Why `key` cannot be a bearer key (None when it can): at least 8 visible ASCII characters, no whitespace.

    A key with a space, a non-breaking space or any non-ASCII character cannot be sent exactly in a header."""
    if len(key) < 8:
        return "has fewer than 8 characters"
    if not all("!" <= c <= "~" for c in key):
        return "contains whitespace, a control character or a non-ASCII character (only visible ASCII is allowed)"
    return None


def read_keys_file(path: Path) -> list[str]:
    """The keys in `path`: one per line, surrounding ASCII spaces/tabs and the line ending removed, blank and
    '#' lines ignored. Raises ValueError naming the file (and the line) when it cannot be used."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"api_keys_file {path}: cannot read: {e.strerror or e}") from None
    keys: list[str] = []
    for n, line in enumerate(raw.split(b"\n"), 1):
        line = line.rstrip(b"\r").strip(b" \t")
        if not line or line.startswith(b"#"):
            continue
        try:
            key = line.decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"api_keys_file {path} line {n}: not valid UTF-8") from None
        problem = _key_problem(key)
        if problem:
            raise ValueError(f"api_keys_file {path} line {n}: the key {problem}")
        if key not in keys:
            keys.append(key)
    if not keys:
        raise ValueError(f"api_keys_file {path}: no key in the file (one key per line; '#' starts a comment)")
    return keys


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SCALABLEMAP_", extra="ignore", validate_default=True)

    # --- model ---
    preset: str = "nano"  # used when no checkpoint is given (a checkpoint carries its own config)
    checkpoint: Path | None = None  # None = the embedded default (nano) when it exists
    device: Literal["auto", "cpu", "cuda"] = "auto"
    batch_mode: Literal["auto", "batched", "sequential"] = "auto"  # auto: CUDA batched, CPU sequential
    dtype: Literal["float32", "bfloat16", "float16"] = "float32"  # autocast compute dtype (heads stay fp32)
    seed: int = 0  # random-init seed when no weights exist (untrained model, WARNING logged)
    # The forward's intra-op threads (torch.set_num_threads, or a session's own); None = the usable cores divided
    # among the inference streams
    torch_threads: int | None = Field(default=None, ge=1)
    # Forwards that run side by side (the batcher's workers, each forming its own batches from the one queue), the
    # cores divided among them. None = auto: on the CPU with the torch engine and 2+ cores, two elastic streams (a
    # forward that starts alone gets every core, two at once one half each: service/runtime.py); else one.
    inference_streams: int | None = Field(default=None, ge=1, le=16)
    # Which engine runs the forward (scalablemap.model.engines): torch (eager), onnxruntime or openvino on the ONNX
    # export of the loaded checkpoint (the [onnx] / [openvino] extras), auto = the fastest installed, measured
    backend: Literal["torch", "onnxruntime", "openvino", "auto"] = "torch"
    onnx: Path | None = None  # an ONNX export of the checkpoint to run; None = export it at start-up (cached)
    export_cache_dir: Path | None = None  # where start-up exports are cached; None = $XDG_CACHE_HOME/scalablemap
    # --backend openvino's INFERENCE_PRECISION_HINT for the float parts: f32 (stated; OpenVINO's own default is
    # bf16 on AVX512_BF16 / AMX CPUs) or bf16 when asked for (docs/export.md: judged by mAP)
    openvino_precision: Literal["f32", "bf16"] = "f32"

    # --- HTTP ---
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    timeout_keep_alive_s: float = Field(default=75.0, gt=0)  # longer than the proxy idle timeout (60 s)
    # HTTP/1.1 parser: auto = httptools (C, llhttp) when installed, else h11 (pure Python)
    http: Literal["auto", "httptools", "h11"] = "auto"
    root_path: str = ""
    # The request head (request line + headers), one limit for both parsers, enforced before the application
    # runs (service/http_protocol.py). 32 KiB: twice Node.js's 16 KiB, above nginx's 8 KiB per line, room for
    # large cookies / auth tokens behind a proxy. A longer request line -> 414, a longer head -> 431.
    max_header_bytes: int = Field(default=32 * 1024, ge=1024, le=1024 * 1024)
    max_headers: int = Field(default=100, ge=8, le=10_000)  # header lines per request; beyond: 431

    # --- batching ---
    max_batch_size: int = Field(default=4, ge=1, le=256)
    max_wait_ms: float | None = Field(default=None, ge=0)  # None = auto: 0 when sequential, 5 batched
    max_queue: int = Field(default=32, ge=1)
    # None = auto: one per usable CPU core, at most one per camera (more threads than cores only add GIL and
    # cache contention to the resize step: measured 20 ms vs 16.5 ms for six images on 2 cores)
    decode_threads: int | None = Field(default=None, ge=1, le=64)
    # Decodes allowed to run beside a forward that has ready work queued behind it; None = auto: the whole decode
    # pool (no gate: gating measured slower on 2 cores, service/cpu_share.py); 0 gates them.
    decode_while_inference: int | None = Field(default=None, ge=0, le=64)

    # --- request limits ---
    max_body_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)  # Triton's default, 64 MiB
    # The per-image limits start from scalablemap.imaging's defaults (ImageLimits, shared with the Ray engine).
    max_image_bytes: int = Field(default=DEFAULT_MAX_IMAGE_BYTES, ge=1024)  # per image part
    max_calibration_bytes: int = Field(default=256 * 1024, ge=256)
    max_image_pixels: int = Field(default=DEFAULT_MAX_IMAGE_PIXELS, ge=1)  # W * H read from the header, before decoding
    max_image_side: int = Field(default=DEFAULT_MAX_IMAGE_SIDE, ge=16)
    # multipart parts read per request: 6 cameras + calibration + a few extras (reported by name); beyond: 413
    max_parts: int = Field(default=16, ge=7, le=1024)
    max_request_timeout_ms: int = Field(default=600_000, ge=1)
    # Full-size decodes (PNG, progressive JPEG: neither can be decoded at reduced scale) of at most this many
    # pixels; None = auto: 64 x the model input (the largest image a baseline JPEG reaches the input from at
    # 1/8 scale; nano 216x384 -> 5.3 Mpx, paper 450x800 -> 23 Mpx), capped by max_image_pixels. Beyond: 413.
    max_decode_pixels: int | None = Field(default=None, ge=1)

    # --- admission of uploads (before the body is read; service/admission.py) ---
    # Prediction requests receiving their body or decoding at once; beyond: 503 + Retry-After at arrival.
    max_uploads: int = Field(default=16, ge=1, le=4096)
    # Body bytes reserved by those uploads together: the declared Content-Length at arrival, or, for a chunked
    # body, the bytes as they arrive; beyond: 503 + Retry-After (at arrival, or mid-body for chunked). 256 MiB =
    # four maximum-size bodies, or about 130 ordinary requests of six 1600x900 JPEGs.
    max_upload_bytes: int = Field(default=256 * 1024 * 1024, ge=1024)
    # A body with no byte for this long is answered 408 (connection closed). Behind a proxy that buffers bodies
    # (nginx does by default) they arrive at LAN speed; 10 s of silence is a dead or hostile client.
    body_stall_timeout_s: float = Field(default=10.0, gt=0, le=3600)
    # After the first body_stall_timeout_s, a body must keep an average of at least this rate (bytes/s): 256 KiB/s
    # (2 Mbit/s) lets an ordinary 2 MB request take 16 s, and a 64 MiB body about 4.5 min; slower: 408.
    body_min_rate: int = Field(default=256 * 1024, ge=0)
    # Give freed heap memory back to the OS (glibc malloc_trim) after requests with a body over 8 MiB, at most
    # once a second (service/runtime.py MemoryTrimmer); off: RSS stays at its high-water mark.
    malloc_trim: bool = True

    # --- auth ---
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)  # empty = no authentication
    api_keys_file: Path | None = None  # one key per line; blank and '#' lines ignored; read once at startup

    # --- lifecycle ---
    drain_delay_s: float = Field(default=1.0, ge=0)  # after SIGTERM: readiness 503, still admitting
    drain_timeout_s: float = Field(default=30.0, gt=0)  # then: stop admitting, wait for in-flight requests
    log_level: str = "INFO"
    log_json: bool = True

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if v is None:
            return []
        if isinstance(v, str):
            s = v.strip(" \t\r\n")  # ASCII only: a Unicode space stays and is refused by the check below
            if not s:
                return []
            if s.startswith("["):
                import json

                return [str(k) for k in json.loads(s)]
            return [k.strip(" \t") for k in s.split(",") if k.strip(" \t")]
        return v

    @field_validator("api_keys")
    @classmethod
    def _non_empty_keys(cls, v):
        for i, k in enumerate(v):
            problem = _key_problem(k)
            if problem:
                raise ValueError(f"api_keys: key #{i + 1} {problem}")
        return v

    @model_validator(mode="after")
    def _upload_budget_fits_a_body(self):
        if self.max_upload_bytes < self.max_body_bytes:
            raise ValueError(
                f"max_upload_bytes ({self.max_upload_bytes}) must be at least max_body_bytes ({self.max_body_bytes}):"
                " a request of the maximum size could never be admitted"
            )
        return self

    @model_validator(mode="after")
    def _read_keys_file(self):
        if self.api_keys_file is not None:
            extra = read_keys_file(self.api_keys_file)
            self.api_keys = list(self.api_keys) + [k for k in extra if k not in self.api_keys]
        return self

    def effective_decode_threads(self) -> int:
        if self.decode_threads is not None:
            return self.decode_threads
        return max(1, min(6, usable_cores()))

    def thread_plan(self) -> ThreadPlan:
        """The forward's threads, the decode pool's and the decodes allowed beside a forward (cpu_share)."""
        return thread_plan(
            usable_cores(),
            self.torch_threads,
            self.effective_decode_threads(),
            self.decode_while_inference,
            self.inference_streams or 1,
        )

    def effective_max_wait_ms(self, batch_mode: str) -> float:
        if self.max_wait_ms is not None:
            return self.max_wait_ms
        # Sequential batches gain nothing from waiting for companions; batched ones trade a little latency.
        return 0.0 if batch_mode == "sequential" else 5.0


__all__ = ["Settings", "read_keys_file"]
