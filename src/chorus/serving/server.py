"""``chorus serve CHECKPOINT``: one policy server for a team (or, with ``--robot``, for one robot).

Wire format (openpi's, so an openpi client can talk to it): on connect the server sends a metadata map
(robots, rates, action layouts and limits, cameras, horizon); each request is one msgpack-numpy map
``{"robot": name, "images": {camera: uint8 (H, W, 3)}, "state": (state_dim,), ["task": str]}`` and the
reply ``{"actions": (H, action_dim) float32, "server_timing": {...}}`` — unpadded, unnormalised, clipped,
in that robot's own layout. ``GET /healthz`` answers 200. A request that fails validation gets one text
frame saying why, then its connection is closed; other robots' sessions are untouched. No pickle.

Hostile input is bounded before it costs anything: a frame's msgpack structure is checked (items,
nesting) before any object is built, each connection has one frame in flight (websockets reads no
further until it is answered), connections are capped and idle ones closed, every error a client's
frame can cause is one ``bad request`` text frame with the client's data cut short, and those lines
are rate-limited in the log.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import logging
import sys
import threading
import time
from typing import Any

from chorus_client.msgpack_numpy import FrameError, packb, unpackb
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from chorus.errors import ChorusError
from chorus.policy import ObservationError, Query, shown
from chorus.serving.batcher import MicroBatcher
from chorus.serving.protocol import ServedPolicy

log = logging.getLogger("chorus.serving")
DEFAULT_MAX_FRAME = 16 << 20  # bytes
MAX_REQUEST_ITEMS = 1024  # msgpack items in one request (two cameras and a state take 44)
MAX_REQUEST_DEPTH = 8  # nesting of a request (query -> images -> camera array map -> shape list)
MAX_ERROR_CHARS = 300  # a bad-request text frame (and its log line) is never longer


class LogLimiter:
    """At most ``burst`` lines at once and ``rate`` per second after that; what it drops is counted and
    reported with the next line it lets through, so a flood of bad frames cannot flood the log."""

    def __init__(self, rate: float = 5.0, burst: int = 20) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.last, self.dropped = float(burst), time.monotonic(), 0

    def info(self, msg: str, *args: Any) -> None:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens < 1:
            self.dropped += 1
            return
        self.tokens -= 1
        if self.dropped:
            log.info("(%d similar lines suppressed)", self.dropped)
            self.dropped = 0
        log.info(msg, *args)


class QuietWebsocketsLog(logging.LoggerAdapter):
    """websockets' own log lines, made safe under attack: per-connection chatter (``connection open``,
    ``connection rejected``) goes to DEBUG, and warnings and errors pass through the server's rate
    limit as one line each, an exception summarised rather than printed as a traceback."""

    def __init__(self, limiter: LogLimiter) -> None:
        super().__init__(logging.getLogger("websockets.server"), {})
        self.limiter = limiter

    def log(self, level: int, msg: object, *args: Any, **kwargs: Any) -> None:
        if level < logging.WARNING:
            if self.logger.isEnabledFor(logging.DEBUG):
                self.logger.log(logging.DEBUG, msg, *args)
            return
        text = str(msg) % args if args else str(msg)
        if kwargs.get("exc_info"):
            error = sys.exc_info()[1]
            if error is not None:
                text = f"{text}: {type(error).__name__}: {error}"
        self.limiter.info("websockets: %s", text[:MAX_ERROR_CHARS])


def bad_request(error: BaseException) -> str:
    """The text frame for a request that failed: 'bad request: <why>', at most MAX_ERROR_CHARS long."""
    why = str(error) if isinstance(error, (FrameError, ChorusError)) else f"malformed request ({type(error).__name__})"
    text = f"bad request: {why}"
    return text if len(text) <= MAX_ERROR_CHARS else text[: MAX_ERROR_CHARS - 3] + "..."


class PolicyServer:
    def __init__(
        self,
        policy: ServedPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        robot: str | None = None,
        api_key: str | None = None,
        max_batch: int = 8,
        window_ms: float = 5.0,
        max_frame_bytes: int = DEFAULT_MAX_FRAME,
        max_connections: int = 64,
        idle_timeout_s: float | None = 120.0,
    ) -> None:
        if robot is not None and robot not in policy.robots:
            raise ChorusError(f"--robot {robot!r}: the checkpoint holds robots {sorted(policy.robots)}")
        if max_connections < 1:
            raise ChorusError(f"--max-connections must be at least 1, got {max_connections}")
        if idle_timeout_s is not None and not idle_timeout_s > 0:
            raise ChorusError(f"--idle-timeout-s must be a positive number of seconds, got {idle_timeout_s}")
        if api_key is not None and not api_key:
            raise ChorusError("the API key is empty")
        self.policy, self.host, self.port, self.robot = policy, host, port, robot
        self.api_key, self.max_batch, self.window_ms = api_key, max_batch, window_ms
        self.max_frame_bytes = max_frame_bytes
        self.max_connections, self.idle_timeout_s = max_connections, idle_timeout_s
        self.sessions = 0  # open websocket sessions
        self._log = LogLimiter()
        meta = policy.metadata()
        if robot is not None:
            meta["robots"] = {robot: meta["robots"][robot]}
        self.metadata = meta
        self.batcher: MicroBatcher | None = None
        self._server: Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.bound_port: int | None = None

    # ------------------------------------------------------------------------------------------ http
    def _process_request(self, connection: ServerConnection, request: Any):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.api_key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        if self.sessions >= self.max_connections:
            self._log.info("refused a connection from %s: %d sessions open", connection.remote_address,
                           self.sessions)  # fmt: skip
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "too many connections\n")
        return None

    # ----------------------------------------------------------------------------------- one session
    def _parse(self, frame: Any) -> Query:
        if isinstance(frame, str):
            raise FrameError("requests are binary msgpack frames")
        msg = unpackb(frame, max_bytes=self.max_frame_bytes, max_items=MAX_REQUEST_ITEMS, max_depth=MAX_REQUEST_DEPTH)
        if not isinstance(msg, dict):
            raise FrameError("a request is a map")
        robot = msg.get("robot", self.robot)
        if robot is None and len(self.metadata["robots"]) == 1:
            robot = next(iter(self.metadata["robots"]))
        if not isinstance(robot, str):
            raise ObservationError(f"say which robot this is: 'robot' one of {sorted(self.metadata['robots'])}")
        if self.robot is not None and robot != self.robot:
            raise ObservationError(f"this server serves only {self.robot!r}, not {shown(robot)}")
        self.policy.check(robot, msg)
        return Query(robot, msg)

    def _infer_checked(self, queries: list[Query]) -> list:
        return self.policy.infer_batch(queries, checked=True)  # every query passed _parse's check

    async def _handler(self, ws: ServerConnection) -> None:
        self.sessions += 1
        try:
            await self._session(ws)
        finally:
            self.sessions -= 1

    async def _session(self, ws: ServerConnection) -> None:
        assert self.batcher is not None
        try:
            await ws.send(packb(self.metadata))
        except ConnectionClosed:
            return
        prev_total: float | None = None
        while True:
            try:
                frame = await asyncio.wait_for(ws.recv(), self.idle_timeout_s)
            except TimeoutError:
                await self._close(ws, CloseCode.GOING_AWAY, f"idle for {self.idle_timeout_s:g} s")
                return
            except ConnectionClosed:
                return
            t0 = time.perf_counter()
            try:
                query = self._parse(frame)
            except Exception as e:  # whatever a client's frame makes go wrong is that client's bad request
                text = bad_request(e)
                self._log.info("%s from %s", text, ws.remote_address)
                await self._fail(ws, text, CloseCode.POLICY_VIOLATION)
                return
            try:
                actions, timing = await self.batcher.submit(query)
            except Exception:
                await self._fail(ws, "internal server error during inference", CloseCode.INTERNAL_ERROR)
                return
            timing_out = {"infer_ms": timing.infer_ms, "queue_ms": timing.queue_ms, "batch_size": timing.batch_size}
            if prev_total is not None:
                timing_out["prev_total_ms"] = prev_total
            try:
                await ws.send(packb({"actions": actions, "server_timing": timing_out}))
            except ConnectionClosed:
                return
            prev_total = (time.perf_counter() - t0) * 1e3

    @staticmethod
    async def _fail(ws: ServerConnection, message: str, code: CloseCode) -> None:
        try:
            await ws.send(message)
        except ConnectionClosed:
            return
        await PolicyServer._close(ws, code, message)

    @staticmethod
    async def _close(ws: ServerConnection, code: CloseCode, reason: str) -> None:
        # A close reason holds at most 123 bytes of UTF-8.
        with contextlib.suppress(ConnectionClosed):
            await ws.close(code, reason.encode()[:120].decode(errors="ignore"))

    # ------------------------------------------------------------------------------------ lifecycle
    async def serve(self, ready: threading.Event | None = None) -> None:
        self._loop = asyncio.get_running_loop()
        self.batcher = MicroBatcher(
            self._infer_checked, max_batch=self.max_batch, window_ms=self.window_ms, senders=lambda: self.sessions
        )
        self.batcher.start()
        async with serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            max_size=self.max_frame_bytes,
            max_queue=1,  # one frame in flight per connection: nothing more is read until it is answered
            process_request=self._process_request,
            logger=QuietWebsocketsLog(self._log),
        ) as server:
            self._server = server
            self.bound_port = next(iter(server.sockets)).getsockname()[1]
            if ready is not None:
                ready.set()
            try:
                await server.serve_forever()
            except asyncio.CancelledError:
                pass
            finally:
                await self.batcher.stop()

    def serve_forever(self) -> None:
        asyncio.run(self.serve())

    def start_in_thread(self) -> int:
        """Serve from a background thread (tests, in-process rollouts) -> the bound port."""
        ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self.serve(ready)), daemon=True)
        self._thread.start()
        if not ready.wait(30):
            raise ChorusError("the policy server did not start")
        assert self.bound_port is not None
        return self.bound_port

    def stop(self) -> None:
        if self._server is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._server.close)
            if getattr(self, "_thread", None) is not None:
                self._thread.join(10)
