"""Every number of the client's retry, timeout and connection policy, in one place (openai-python style)."""

from __future__ import annotations

# Per-try timeout of one HTTP request in seconds (connect, read, write, pool): a retry gets a fresh budget.
DEFAULT_TIMEOUT: float = 60.0
DEFAULT_CONNECT_TIMEOUT: float = 5.0

# Retries after the first try (so at most DEFAULT_MAX_RETRIES + 1 tries per call).
DEFAULT_MAX_RETRIES: int = 3

# Capped exponential backoff: INITIAL_RETRY_DELAY * 2**n, at most MAX_RETRY_DELAY, times a jitter factor drawn
# uniformly from [1 - RETRY_JITTER, 1].
INITIAL_RETRY_DELAY: float = 0.5
MAX_RETRY_DELAY: float = 8.0
RETRY_JITTER: float = 0.25

# A server's Retry-After is honoured when it lies in (0, MAX_RETRY_AFTER] seconds; longer waits fall back to backoff.
MAX_RETRY_AFTER: float = 60.0

# Statuses that are retried (the service answers 503 + Retry-After when its queue is full or it is not ready).
# Every other status, 4xx and 5xx alike, is raised at once: a 500 is a bug, not congestion, and a 504 (the call's own
# X-Request-Timeout-Ms passed while it was queued; GatewayTimeoutError) would meet the same backlog again. The
# decision that uses these numbers is client/_retry.py.
RETRY_STATUSES: frozenset[int] = frozenset({429, 503})

# Failover: after a connection failure a server is skipped for SERVER_COOLDOWN seconds (doubling per consecutive
# failure, capped at MAX_SERVER_COOLDOWN) while another one is available.
SERVER_COOLDOWN: float = 2.0
MAX_SERVER_COOLDOWN: float = 30.0

# Connection pool (per client, shared by every base URL). Keep-alive shorter than uvicorn's default of 5 s so the
# client never reuses a connection the server is about to close.
MAX_CONNECTIONS: int = 64
MAX_KEEPALIVE_CONNECTIONS: int = 32
KEEPALIVE_EXPIRY: float = 4.0

# Encoding of in-memory images (numpy arrays, PIL images).
DEFAULT_IMAGE_FORMAT: str = "jpeg"
JPEG_QUALITY: int = 95
# Light uploads (images downscaled to the served model's input size before upload, docs/geo-and-uploads.md):
# how they are re-encoded, and how long after a failed GET /v1/model (the input size) the client asks again.
LIGHT_IMAGE_FORMAT: str = "jpeg"
LIGHT_JPEG_QUALITY: int = 95  # 4:4:4; docs/geo-and-uploads.md has the measurement behind the choice
UPLOAD_SIZE_RETRY: float = 30.0

# Header names.
REQUEST_ID_HEADER: str = "X-Request-Id"
REQUEST_TIMEOUT_HEADER: str = "X-Request-Timeout-Ms"
RETRY_COUNT_HEADER: str = "X-Retry-Count"
# The per-try timeout is sent as X-Request-Timeout-Ms (the server drops the job once it has passed) when it is at
# most this long (the service's default max_request_timeout_ms).
MAX_REQUEST_TIMEOUT_MS: int = 600_000
