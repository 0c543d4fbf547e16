"""``chorus serve CHECKPOINT``: one policy server for a team (or, with ``--robot``, for one robot).

Wire format (openpi's, so an openpi client can talk to it): on connect the server sends a metadata map
(robots, rates, action layouts and limits, cameras, horizon); each request is one msgpack-numpy map
``{"robot": name, "images": {camera: uint8 (H, W, 3)}, "state": (state_dim,), ["task": str]}`` and the
reply ``{"actions": (H, action_dim) float32, "server_timing": {...}}`` — unpadded, unnormalised, clipped,
in that robot's own layout. ``GET /healthz`` answers 200. A request that fails validation gets one text
frame saying why, then its connection is closed; other robots' sessions are untouched. No pickle.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import logging
import threading
import time
from typing import Any

from chorus_client.msgpack_numpy import FrameError, packb, unpackb
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from chorus.errors import ChorusError
from chorus.policy import ObservationError, Policy, Query
from chorus.serving.batcher import MicroBatcher

log = logging.getLogger("chorus.serving")
DEFAULT_MAX_FRAME = 16 << 20  # bytes


class PolicyServer:
    def __init__(
        self,
        policy: Policy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        robot: str | None = None,
        api_key: str | None = None,
        max_batch: int = 8,
        window_ms: float = 5.0,
        max_frame_bytes: int = DEFAULT_MAX_FRAME,
    ) -> None:
        if robot is not None and robot not in policy.robots:
            raise ChorusError(f"--robot {robot!r}: the checkpoint holds robots {sorted(policy.robots)}")
        self.policy, self.host, self.port, self.robot = policy, host, port, robot
        self.api_key, self.max_batch, self.window_ms = api_key, max_batch, window_ms
        self.max_frame_bytes = max_frame_bytes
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
        return None

    # ----------------------------------------------------------------------------------- one session
    def _parse(self, frame: Any) -> Query:
        if isinstance(frame, str):
            raise FrameError("requests are binary msgpack frames")
        msg = unpackb(frame, max_bytes=self.max_frame_bytes)
        if not isinstance(msg, dict):
            raise FrameError("a request is a map")
        robot = msg.get("robot", self.robot)
        if robot is None and len(self.metadata["robots"]) == 1:
            robot = next(iter(self.metadata["robots"]))
        if not isinstance(robot, str):
            raise ObservationError(f"say which robot this is: 'robot' one of {sorted(self.metadata['robots'])}")
        if self.robot is not None and robot != self.robot:
            raise ObservationError(f"this server serves only {self.robot!r}, not {robot!r}")
        self.policy.check(robot, msg)
        return Query(robot, msg)

    def _infer_checked(self, queries: list[Query]) -> list:
        return self.policy.infer_batch(queries, checked=True)  # every query passed _parse's check

    async def _handler(self, ws: ServerConnection) -> None:
        assert self.batcher is not None
        await ws.send(packb(self.metadata))
        prev_total: float | None = None
        while True:
            try:
                frame = await ws.recv()
            except ConnectionClosed:
                return
            t0 = time.perf_counter()
            try:
                query = self._parse(frame)
            except (FrameError, ChorusError) as e:
                log.info("bad request from %s: %s", ws.remote_address, e)
                await self._fail(ws, f"bad request: {e}", CloseCode.POLICY_VIOLATION)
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
            await ws.close(code, message[:120])
        except ConnectionClosed:
            pass

    # ------------------------------------------------------------------------------------ lifecycle
    async def serve(self, ready: threading.Event | None = None) -> None:
        self._loop = asyncio.get_running_loop()
        self.batcher = MicroBatcher(self._infer_checked, max_batch=self.max_batch, window_ms=self.window_ms)
        self.batcher.start()
        async with serve(
            self._handler,
            self.host,
            self.port,
            compression=None,
            max_size=self.max_frame_bytes,
            process_request=self._process_request,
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
