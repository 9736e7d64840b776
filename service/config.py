"""Service settings: one pydantic-settings object, every field settable as SCALABLEMAP_<FIELD> (env) or by CLI.

List values (api_keys) take JSON (`["k1","k2"]`) or a comma-separated string.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SCALABLEMAP_", extra="ignore", validate_default=True)

    # --- model ---
    preset: str = "nano"  # used when no checkpoint is given (a checkpoint carries its own config)
    checkpoint: Path | None = None  # None = the embedded default (nano) when it exists
    device: Literal["auto", "cpu", "cuda"] = "auto"
    batch_mode: Literal["auto", "batched", "sequential"] = "auto"  # auto: CUDA batched, CPU sequential
    dtype: Literal["float32", "bfloat16", "float16"] = "float32"  # autocast compute dtype (heads stay fp32)
    seed: int = 0  # random-init seed when no weights exist (untrained model, WARNING logged)
    torch_threads: int | None = Field(default=None, ge=1)  # torch.set_num_threads; None = torch default

    # --- HTTP ---
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    timeout_keep_alive_s: float = Field(default=75.0, gt=0)  # longer than the proxy idle timeout (60 s)
    # HTTP/1.1 parser: auto = httptools (C, llhttp) when installed, else h11 (pure Python)
    http: Literal["auto", "httptools", "h11"] = "auto"
    root_path: str = ""

    # --- batching ---
    max_batch_size: int = Field(default=4, ge=1, le=256)
    max_wait_ms: float | None = Field(default=None, ge=0)  # None = auto: 0 when sequential, 5 batched
    max_queue: int = Field(default=32, ge=1)
    # None = auto: one per usable CPU core, at most one per camera (more threads than cores only add GIL and
    # cache contention to the resize step: measured 20 ms vs 16.5 ms for six images on 2 cores)
    decode_threads: int | None = Field(default=None, ge=1, le=64)

    # --- request limits ---
    max_body_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)  # Triton's default, 64 MiB
    max_image_bytes: int = Field(default=16 * 1024 * 1024, ge=1024)  # per image part
    max_calibration_bytes: int = Field(default=256 * 1024, ge=256)
    max_image_pixels: int = Field(default=40_000_000, ge=1)  # W * H read from the header, before decoding
    max_image_side: int = Field(default=8192, ge=16)
    # multipart parts read per request: 6 cameras + calibration + a few extras (reported by name); beyond: 413
    max_parts: int = Field(default=16, ge=7, le=1024)
    max_request_timeout_ms: int = Field(default=600_000, ge=1)

    # --- auth ---
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)  # empty = no authentication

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
            s = v.strip()
            if not s:
                return []
            if s.startswith("["):
                import json

                return [str(k) for k in json.loads(s)]
            return [k.strip() for k in s.split(",") if k.strip()]
        return v

    @field_validator("api_keys")
    @classmethod
    def _non_empty_keys(cls, v):
        for k in v:
            if len(k) < 8:
                raise ValueError("api_keys: every key must have at least 8 characters")
        return v

    def effective_decode_threads(self) -> int:
        if self.decode_threads is not None:
            return self.decode_threads
        import os

        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cores = os.cpu_count() or 1
        return max(1, min(6, cores))

    def effective_max_wait_ms(self, batch_mode: str) -> float:
        if self.max_wait_ms is not None:
            return self.max_wait_ms
        # Sequential batches gain nothing from waiting for companions; batched ones trade a little latency.
        return 0.0 if batch_mode == "sequential" else 5.0


__all__ = ["Settings"]
