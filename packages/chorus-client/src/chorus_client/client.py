"""A blocking websocket client for a CHORUS (or openpi) policy server.

One client per robot: it sends only that robot's own observation and gets back its own action chunk,
already in its own layout and units.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus, InvalidURI
from websockets.sync.client import ClientConnection, connect

from chorus_client.msgpack_numpy import FrameError, packb, unpackb


class PolicyError(RuntimeError):
    """The server refused a request or could not be reached."""


class PolicyClient:
    """``PolicyClient(host, port, robot="kinova")``; ``infer(obs) -> {"actions": (H, d), "server_timing": ...}``."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        robot: str | None = None,
        api_key: str | None = None,
        connect_timeout_s: float = 30.0,
        max_frame_bytes: int = 64 << 20,
    ) -> None:
        self.uri = f"ws://{host}:{port}"
        self.robot = robot
        self.max_frame_bytes = max_frame_bytes
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._connect_timeout = connect_timeout_s
        self._ws, self.metadata = self._connect(self._headers, connect_timeout_s)

    def _connect(self, headers: dict | None, timeout: float) -> tuple[ClientConnection, dict[str, Any]]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                conn = connect(self.uri, additional_headers=headers, compression=None, max_size=self.max_frame_bytes,
                               open_timeout=max(1.0, deadline - time.monotonic()))  # fmt: skip
                ws = conn.__enter__()  # the connection lives as long as this client (closed in close())
                break
            except InvalidStatus as e:
                raise PolicyError(f"{self.uri} refused the connection ({e.response.status_code})") from None
            except InvalidURI as e:
                raise PolicyError(str(e)) from None
            except (OSError, TimeoutError) as e:
                if time.monotonic() > deadline:
                    raise PolicyError(f"no policy server at {self.uri} ({e})") from None
                time.sleep(0.2)
        meta = self._recv(ws)
        if not isinstance(meta, dict):
            raise PolicyError("the server's first frame is not a metadata map")
        return ws, meta

    def _recv(self, ws: ClientConnection) -> Any:
        try:
            frame = ws.recv()
        except ConnectionClosed as e:
            raise PolicyError(f"the server closed the connection ({e.rcvd.reason if e.rcvd else e})") from None
        if isinstance(frame, str):  # the error frame, sent before the server closes
            raise PolicyError(f"server error: {frame}")
        try:
            return unpackb(frame, max_bytes=self.max_frame_bytes)
        except FrameError as e:
            raise PolicyError(f"malformed reply: {e}") from None

    @property
    def spec(self) -> dict[str, Any]:
        """This robot's entry of the metadata: control_hz, action_dim, action_low/high, cameras, horizon."""
        robots = self.metadata.get("robots", {})
        name = self.robot or (next(iter(robots)) if len(robots) == 1 else None)
        if name not in robots:
            raise PolicyError(f"the server serves robots {sorted(robots)}, not {self.robot!r}")
        return robots[name]

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One query: ``obs`` holds ``images`` {camera: uint8 (H, W, 3)}, ``state`` (state_dim,) and
        optionally ``task`` (corpus-trained policies); the robot's name is added."""
        msg = dict(obs)
        if self.robot is not None:
            msg.setdefault("robot", self.robot)
        frame = packb(msg)
        try:
            self._ws.send(frame)
        except ConnectionClosed as e:
            if not _closed_idle(e):
                raise PolicyError(f"the server closed the connection ({e})") from None
            # The server closed this session while the robot was quiet (its idle timeout): a new one.
            self._ws.close()
            self._ws, self.metadata = self._connect(self._headers, self._connect_timeout)
            try:
                self._ws.send(frame)
            except ConnectionClosed as e2:
                raise PolicyError(f"the server closed the connection ({e2})") from None
        reply = self._recv(self._ws)
        if not isinstance(reply, dict) or "actions" not in reply:
            raise PolicyError("reply holds no actions")
        return reply

    def request(self, obs: dict[str, Any]) -> np.ndarray:
        """Just the action chunk (H, action_dim) float32."""
        return np.asarray(self.infer(obs)["actions"], dtype=np.float32)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _closed_idle(e: ConnectionClosed) -> bool:
    """The server ended the session with 1001 (going away) before this request was sent: its idle timeout."""
    return e.rcvd is not None and e.rcvd.code == 1001
