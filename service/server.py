"""Run the app under uvicorn programmatically, with our own SIGTERM/SIGINT handling.

First signal: readiness goes 503 at once; predictions are still admitted for `drain_delay_s` (load balancers
and Kubernetes endpoints deregister the pod meanwhile), then new predictions get 503 + Retry-After while
every admitted request finishes (at most `drain_timeout_s`; a body still arriving gets half of it, then 503);
then uvicorn stops within SHUTDOWN_GRACE_S more (listener closed, idle keep-alive connections closed, lifespan
shutdown) and the process exits 0. A second signal forces the exit.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable

import uvicorn

from .app import create_app
from .config import Settings
from .http_protocol import protocol_class
from .protocol import Predictor

log = logging.getLogger("scalablemap.service")

SHUTDOWN_GRACE_S = 2  # uvicorn's own wait for connections after our drain (int: uvicorn's type)


class DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, runtime, settings: Settings):
        super().__init__(config)
        self.runtime = runtime
        self.settings = settings
        self._drain_started = False
        self.exit_code = 0

    def handle_exit(self, sig: int, frame) -> None:  # runs in the main thread (signal handler)
        if self._drain_started:
            log.warning("second signal %s: forcing exit", signal.Signals(sig).name)
            self.force_exit = True
            self.should_exit = True
            return
        self._drain_started = True
        self.runtime.begin_drain()
        threading.Thread(target=self._drain, name="drain", daemon=True).start()

    def _drain(self) -> None:
        s = self.settings
        t0 = time.monotonic()
        if s.drain_delay_s > 0:
            time.sleep(s.drain_delay_s)
        self.runtime.stop_admitting()
        idle = self.runtime.wait_idle(s.drain_timeout_s)
        log.info(
            "drain finished" if idle else "drain timeout: exiting with requests in flight",
            extra={"drain_s": round(time.monotonic() - t0, 3), "inflight": self.runtime.inflight},
        )
        self.should_exit = True

    def fatal(self) -> None:
        """Model load failed: exit non-zero (the orchestrator restarts us)."""
        self.exit_code = 3
        self.should_exit = True


def build_server(
    settings: Settings, predictor_factory: Callable[[Settings], Predictor] | None = None
) -> DrainingServer:
    app = create_app(settings, predictor_factory)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=None,  # our JSON logging (service/logs.py)
        access_log=False,
        lifespan="on",
        # httptools (C parser) when installed: the 1-2 MB bodies parse faster than with h11. Our subclasses add
        # one request-head limit for both parsers and problem+json framing errors (service/http_protocol.py).
        http=protocol_class(settings.http, settings.max_header_bytes, settings.max_headers),
        h11_max_incomplete_event_size=settings.max_header_bytes,
        loop="auto",  # uvloop when installed
        timeout_keep_alive=int(settings.timeout_keep_alive_s),
        # Our drain (below) already waited for the admitted requests, and bodies still arriving were cut off at
        # half the drain timeout; what uvicorn still waits for gets a short grace, so SIGTERM -> exit stays
        # within drain_delay_s + drain_timeout_s + SHUTDOWN_GRACE_S.
        timeout_graceful_shutdown=SHUTDOWN_GRACE_S,
        server_header=False,
        backlog=2048,
    )
    server = DrainingServer(config, app.state.runtime, settings)
    app.state.runtime.fatal_callback = server.fatal
    return server


def serve(settings: Settings, predictor_factory: Callable[[Settings], Predictor] | None = None) -> int:
    server = build_server(settings, predictor_factory)
    server.run()
    return server.exit_code


__all__ = ["DrainingServer", "build_server", "serve"]
