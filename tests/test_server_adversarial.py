"""The policy server under attack: every kind of hostile frame is refused with one short line and a
close, cheaply, while a well-formed robot keeps getting answers; connections are capped, idle ones
closed, the log stays clean and bounded, and the API key need not be on the command line."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from chorus_client import PolicyClient, PolicyError, unpackb
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from chorus.commands.serve import resolve_api_key
from chorus.errors import ChorusError
from chorus.policy import Policy
from chorus.serving import hostile
from chorus.serving.server import MAX_ERROR_CHARS, PolicyServer
from chorus.training.presets import get_preset
from chorus.training.trainer import train

#: A well-formed robot's query must come back within this while the server is attacked. Quiet, one
#: takes ~20 ms here; a frame that stalls the event loop (16 MiB of empty lists) used to cost ~10 s.
STEADY_BOUND_S = 2.5


def rss_mb(pid: int | str = "self", field: str = "VmRSS") -> float:
    """Resident memory of a process (VmRSS), or its peak so far (VmHWM), in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/{pid}/status")


def serve_in_a_process(
    checkpoint: Path, log: Path, *args: str, env: dict | None = None
) -> tuple[subprocess.Popen, int]:
    """`chorus serve` in its own process, as deployed (its memory is its own), logging to ``log``."""
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    cmd = [sys.executable, "-m", "chorus.cli", "serve", str(checkpoint), "--port", str(port), *args]
    with log.open("wb") as f:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=f)
    for _ in range(600):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                return proc, port
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"chorus serve did not come up: {log.read_text()[-2000:]}")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("adversarial") / "runs"
    cfg = get_preset("debug").replace(exp_name="a", runs_dir=str(runs), num_steps=1, val_every=0, save_every=1)
    return train(cfg, show_progress=False).checkpoint


@pytest.fixture(scope="module")
def policy(checkpoint: Path) -> Policy:
    return Policy.load(checkpoint)


def good_query(policy: Policy, robot: str = "yam", seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    spec = policy.robots[robot].spec
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    return {"robot": robot, "images": images, "state": rng.normal(size=spec.state_dim).astype(np.float32)}


class SteadyRobot(threading.Thread):
    """A well-formed robot querying in a loop for as long as the attack lasts."""

    def __init__(self, port: int, query: dict) -> None:
        super().__init__(daemon=True)
        self.client = PolicyClient("127.0.0.1", port, robot=query["robot"])
        self.query, self.latencies, self.errors = query, [], []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            t = time.perf_counter()
            try:
                a = self.client.request(self.query)
                assert a.shape[1] == 7 and np.isfinite(a).all()
            except Exception as e:  # recorded, and the test fails on it
                self.errors.append(repr(e))
                return
            self.latencies.append(time.perf_counter() - t)

    def finish(self) -> None:
        self.stop.set()
        self.join(30)
        self.client.close()


def send_hostile(port: int, frame: hostile.Frame) -> tuple[str | None, int | None]:
    """One hostile session -> (the text frame the server answered, if any; the close code)."""
    with connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=30) as ws:
        unpackb(ws.recv(timeout=30))  # metadata
        try:
            ws.send(frame)
            reply = ws.recv(timeout=30)
        except ConnectionClosed as e:
            return None, e.rcvd.code if e.rcvd else None
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        return reply, closed.value.rcvd.code if closed.value.rcvd else None


def test_every_hostile_kind_is_refused_in_one_line_while_a_robot_keeps_going(policy, caplog) -> None:
    caplog.set_level(logging.INFO, logger="chorus.serving")
    server = PolicyServer(policy, port=0)
    port = server.start_in_thread()
    steady = SteadyRobot(port, good_query(policy))
    steady.start()
    rng = np.random.default_rng(0)
    before = rss_mb()  # this process: the server and the attacker
    try:
        for kind in hostile.KINDS:
            answered = len(steady.latencies)
            reply, code = send_hostile(port, hostile.make(kind, rng, good_query(policy, seed=1)))
            deadline = time.monotonic() + STEADY_BOUND_S
            while len(steady.latencies) == answered and not steady.errors and time.monotonic() < deadline:
                time.sleep(0.005)
            assert len(steady.latencies) > answered, f"the steady robot got no answer around {kind!r}"
            if hostile.expect(kind) == "bad request":
                assert isinstance(reply, str) and reply.startswith("bad request: "), (kind, reply)
                assert len(reply) <= MAX_ERROR_CHARS, (kind, len(reply))
                assert code == 1008, (kind, code)
            else:
                assert reply is None and code == 1009, (kind, reply, code)
    finally:
        steady.finish()
        server.stop()
    assert not steady.errors
    assert len(steady.latencies) >= len(hostile.KINDS) and max(steady.latencies) < STEADY_BOUND_S
    assert rss_mb() - before < 200  # several 16 MiB frames came and went
    records = [r for r in caplog.records if r.name == "chorus.serving"]
    assert not [r for r in records if r.exc_info], "a traceback reached the log"
    assert all(len(r.getMessage()) <= MAX_ERROR_CHARS + 40 for r in records)  # capped, not 4 MB lines
    assert any("bad request" in r.getMessage() for r in records)


HANDSHAKE = (
    b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
)


def test_raw_protocol_violations_close_the_connection(policy) -> None:
    server = PolicyServer(policy, port=0)
    port = server.start_in_thread()
    try:
        violations = (
            b"\x81\x05hello",  # an unmasked client frame
            b"\x8f\x80\x00\x00\x00\x00",  # a reserved opcode
            b"\x09\x80\x00\x00\x00\x00",  # a fragmented control frame (ping without FIN)
            b"\x88\x82\x00\x00\x00\x00\x03\xe7",  # a close with the invalid code 999
        )
        for junk in violations:
            with socket.create_connection(("127.0.0.1", port), timeout=15) as sk:
                sk.sendall(HANDSHAKE)
                buf = b""
                while b"\r\n\r\n" not in buf:
                    buf += sk.recv(4096)
                assert b"101" in buf.split(b"\r\n")[0]
                sk.sendall(junk)
                deadline = time.monotonic() + 15
                while time.monotonic() < deadline and sk.recv(65536):
                    pass  # the server's metadata and close frame, then EOF
                assert time.monotonic() < deadline, junk
        with PolicyClient("127.0.0.1", port, robot="yam") as c:  # and it still serves
            assert c.request(good_query(policy)).shape[1] == 7
    finally:
        server.stop()


def test_connections_are_capped_and_idle_sessions_closed(policy) -> None:
    server = PolicyServer(policy, port=0, max_connections=3, idle_timeout_s=0.5)
    port = server.start_in_thread()
    try:
        clients = [PolicyClient("127.0.0.1", port, robot="yam") for _ in range(3)]
        with pytest.raises(PolicyError, match="503"):
            PolicyClient("127.0.0.1", port, robot="yam", connect_timeout_s=2)
        with pytest.raises(InvalidStatus) as refused:
            connect(f"ws://127.0.0.1:{port}", open_timeout=10)
        assert refused.value.response.status_code == 503
        time.sleep(1.5)  # all three idle past the timeout
        deadline = time.monotonic() + 10
        while server.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.sessions == 0  # closed by the server
        # A robot that was quiet that long gets a new session on its next query, transparently.
        assert clients[0].request(good_query(policy)).shape[1] == 7
        for c in clients:
            c.close()
        with connect(f"ws://127.0.0.1:{port}", open_timeout=10) as ws:
            unpackb(ws.recv(timeout=10))
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1001 and closed.value.rcvd.reason == "idle for 0.5 s"
    finally:
        server.stop()
    with pytest.raises(ChorusError, match="max-connections"):
        PolicyServer(policy, max_connections=0)
    with pytest.raises(ChorusError, match="idle-timeout"):
        PolicyServer(policy, idle_timeout_s=0)


def test_the_api_key_comes_from_a_file_or_the_environment(tmp_path: Path) -> None:
    key_file = tmp_path / "key"
    key_file.write_text("s3cret\n")
    key_file.chmod(0o600)
    assert resolve_api_key(None, key_file, None) == "s3cret"
    assert resolve_api_key(None, None, "from-env") == "from-env"
    assert resolve_api_key("flag", None, "from-env") == "flag"
    assert resolve_api_key(None, None, None) is None
    with pytest.raises(ChorusError, match="not both"):
        resolve_api_key("flag", key_file, None)
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ChorusError, match="empty"):
        resolve_api_key(None, tmp_path / "empty", None)
    with pytest.raises(ChorusError, match="cannot read"):
        resolve_api_key(None, tmp_path / "missing", None)
    with pytest.raises(ChorusError, match="CHORUS_API_KEY is set but empty"):
        resolve_api_key(None, None, " ")


def test_chorus_serve_takes_its_key_from_the_environment_not_the_command_line(
    checkpoint: Path, policy, tmp_path: Path
) -> None:
    proc, port = serve_in_a_process(checkpoint, tmp_path / "serve.log", env={"CHORUS_API_KEY": "s3cret"})
    try:
        assert b"s3cret" not in Path(f"/proc/{proc.pid}/cmdline").read_bytes()
        with pytest.raises(PolicyError, match="401"):
            PolicyClient("127.0.0.1", port, robot="yam", connect_timeout_s=5)
        with PolicyClient("127.0.0.1", port, robot="yam", api_key="s3cret") as c:
            assert c.request(good_query(policy)).shape[1] == 7
    finally:
        proc.terminate()
        proc.wait(30)


@pytest.mark.slow
def test_ten_thousand_hostile_frames_from_three_connections(checkpoint: Path, policy, tmp_path: Path) -> None:
    """The goals of the hardening, on `chorus serve` in its own process: 0 crashes, 0 hung sessions and
    0 tracebacks over >= 10,000 hostile frames from 3 connections at once (every 16 MiB kind included);
    the steady robot's worst query stays bounded; the server's RSS grows by < 200 MB at its peak."""
    proc, port = serve_in_a_process(checkpoint, tmp_path / "serve.log")
    steady = SteadyRobot(port, good_query(policy))
    steady.start()
    while len(steady.latencies) < 5:
        time.sleep(0.05)
    before = rss_mb(proc.pid)
    counts, failures = [0, 0, 0], []
    heavy = [k for k in hostile.KINDS if "MiB" in k or "1 MB" in k]
    cheap = [k for k in hostile.KINDS if k not in heavy]

    def attacker(i: int) -> None:
        rng = np.random.default_rng(100 + i)
        while counts[i] < 3400:
            n = counts[i]
            kind = heavy[(n // 50) % len(heavy)] if n % 50 == 0 else cheap[n % len(cheap)]  # 2 % are 1-17 MiB
            try:
                reply, code = send_hostile(port, hostile.make(kind, rng, good_query(policy, seed=2)))
                ok = (reply or "").startswith("bad request") if hostile.expect(kind) == "bad request" else code == 1009
                if not ok:
                    failures.append((kind, reply, code))
            except Exception as e:
                failures.append((kind, repr(e)))
            counts[i] += 1

    threads = [threading.Thread(target=attacker, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(1800)
    steady.finish()
    peak = rss_mb(proc.pid, "VmHWM")
    alive = proc.poll() is None
    proc.terminate()
    proc.wait(30)
    log = (tmp_path / "serve.log").read_bytes()
    assert alive and sum(counts) >= 10_000 and not failures[:5] and not steady.errors
    assert max(steady.latencies) < STEADY_BOUND_S
    assert peak - before < 200, (before, peak)
    assert b"Traceback" not in log and len(log) < 1 << 20  # rate-limited: ~5 lines a second at most
