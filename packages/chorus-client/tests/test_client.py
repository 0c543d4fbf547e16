"""PolicyClient against a small websocket server made here (no CHORUS server, no torch): metadata, the
robot's name on every query, error frames, refused connections, and a new session after an idle close."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from chorus_client import PolicyClient, PolicyError, packb, unpackb
from websockets.sync.server import ServerConnection, serve

META = {"robots": {"arx": {"control_hz": 10.0, "action_dim": 3}}}


@contextmanager
def server(handler) -> Iterator[int]:
    srv = serve(handler, "127.0.0.1", 0)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        yield srv.socket.getsockname()[1]
    finally:
        srv.shutdown()
        t.join(5)


def echo(seen: list[dict], close_after: int | None = None):
    """Metadata, then for each query a chunk whose rows are the query's state; closes 1001 (going away,
    as an idle timeout does) after ``close_after`` replies."""

    def handler(ws: ServerConnection) -> None:
        ws.send(packb(META))
        for n, frame in enumerate(ws, 1):
            obs = unpackb(frame)
            seen.append(obs)
            if obs.get("state") is None:
                ws.send("bad request: no state")
                ws.close(1008)
                return
            ws.send(packb({"actions": np.tile(obs["state"], (4, 1))}))
            if close_after is not None and n >= close_after:
                ws.close(1001, "idle")
                return

    return handler


def test_queries_carry_the_robot_and_return_its_chunk() -> None:
    seen: list[dict] = []
    with server(echo(seen)) as port, PolicyClient("127.0.0.1", port, robot="arx") as c:
        assert c.metadata == META and c.spec == META["robots"]["arx"]
        chunk = c.request({"state": np.arange(3, dtype=np.float32)})
        assert chunk.dtype == np.float32 and chunk.shape == (4, 3) and np.array_equal(chunk[2], [0, 1, 2])
    assert seen[0]["robot"] == "arx"


def test_an_error_frame_and_an_unknown_robot_are_policy_errors() -> None:
    with server(echo([])) as port:
        with PolicyClient("127.0.0.1", port, robot="yam") as c, pytest.raises(PolicyError, match="not 'yam'"):
            c.spec  # noqa: B018
        with PolicyClient("127.0.0.1", port) as c, pytest.raises(PolicyError, match="server error: bad request"):
            c.infer({"images": {}})


def test_a_new_session_after_the_server_closes_an_idle_one() -> None:
    seen: list[dict] = []
    with server(echo(seen, close_after=1)) as port, PolicyClient("127.0.0.1", port, robot="arx") as c:
        c.request({"state": np.zeros(3, np.float32)})
        import time

        time.sleep(0.2)  # the server has closed the session (1001) by now
        assert c.request({"state": np.ones(3, np.float32)})[0].tolist() == [1, 1, 1]
    assert len(seen) == 2


def test_refused_and_absent_servers_are_policy_errors() -> None:
    def refuse(conn, request):
        return conn.respond(401, "no key\n")

    srv = serve(echo([]), "127.0.0.1", 0, process_request=refuse)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    port = srv.socket.getsockname()[1]
    try:
        with pytest.raises(PolicyError, match=r"refused the connection \(401\)"):
            PolicyClient("127.0.0.1", port, api_key="wrong")
    finally:
        srv.shutdown()
        t.join(5)
    # closed now: nothing listens on that port
    with pytest.raises(PolicyError, match="no policy server"):
        PolicyClient("127.0.0.1", port, connect_timeout_s=0.5)
