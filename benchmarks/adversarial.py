"""The policy server under attack: a well-formed robot's latency quiet versus under a flood of hostile
frames, and the server's memory.

    python benchmarks/adversarial.py [--config pi05_tiny] [--queries 200] [--attackers 3]
                                     [--out benchmarks/results/adversarial.json]

A checkpoint of ``--config`` (random weights, two robots) is served by ``chorus serve`` in its own
process. One robot queries ``queries`` times back to back, quiet; then again while ``attackers``
connections (threads of one separate process) send the hostile frames of ``chorus.serving.hostile``
without pause, each on a fresh session (the server closes a session after its first bad frame): every
kind in turn, one frame in fifty a 1-17 MiB one. Reported: the robot's p50/p99/max round trip in each
phase and their ratio, hostile frames sent and answered as required, the server's RSS before and at its
peak (VmHWM), and its log (lines, tracebacks). Prints a table and writes JSON.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from chorus_client import PolicyClient, unpackb
from rich.console import Console
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from chorus.policy import Policy
from chorus.serving import hostile
from common import args_dict, machine, save, table
from serving import make_checkpoint, obs_for, start_server


@dataclass(frozen=True)
class Args:
    config: str = "pi05_tiny"
    queries: int = 200  # the steady robot's queries per phase
    attackers: int = 3  # hostile connections at once
    server_threads: int = 1  # torch threads of the server (the attackers take the other core)
    out: Path = Path("benchmarks/results/adversarial.json")


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} for process {pid}")


def one_hostile(port: int, frame: hostile.Frame) -> tuple[str | None, int | None]:
    with connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=30) as ws:
        unpackb(ws.recv(timeout=30))
        try:
            ws.send(frame)
            reply = ws.recv(timeout=30)
        except ConnectionClosed as e:
            return None, e.rcvd.code if e.rcvd else None
        try:
            ws.recv(timeout=10)
        except ConnectionClosed as e:
            return reply, e.rcvd.code if e.rcvd else None
        return reply, None  # not closed: a failure


def attack(port: int, query: dict, connections: int, stop: mp.Event, result: mp.Queue) -> None:
    """Hostile frames from ``connections`` threads until ``stop``; puts (sent, answered as required).
    At the lowest CPU priority: a real attacker has a machine of its own, so on a small host the flood
    should cost the server what handling it costs, not the cycles spent making it."""
    os.nice(19)
    heavy = [k for k in hostile.KINDS if "MiB" in k or "1 MB" in k]
    cheap = [k for k in hostile.KINDS if k not in heavy]
    counts = [[0, 0] for _ in range(connections)]

    def worker(i: int) -> None:
        rng = np.random.default_rng(i)
        n = 0
        while not stop.is_set():
            kind = heavy[(n // 50) % len(heavy)] if n % 50 == 0 else cheap[n % len(cheap)]
            n += 1
            try:
                reply, code = one_hostile(port, hostile.make(kind, rng, query))
                want = hostile.expect(kind)
                ok = (reply or "").startswith("bad request") and code == 1008 if want == "bad request" else code == 1009
            except Exception:
                ok = False
            counts[i][0] += 1
            counts[i][1] += int(ok)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(connections)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    result.put((sum(c[0] for c in counts), sum(c[1] for c in counts)))


def steady(port: int, robot: str, obs: dict, n: int) -> list[float]:
    times = []
    with PolicyClient("127.0.0.1", port, robot=robot) as c:
        for _ in range(3):
            c.infer(obs)  # warm-up
        for _ in range(n):
            t = time.perf_counter()
            c.infer(obs)
            times.append((time.perf_counter() - t) * 1e3)
    return times


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q))


def main(args: Args) -> dict:
    console = Console()
    root = Path(tempfile.mkdtemp(prefix="chorus_bench_adversarial_"))
    ckpt = make_checkpoint(args.config, root)
    policy = Policy.load(ckpt)
    robot = "yam"
    obs = obs_for(policy, robot, np.random.default_rng(0))
    log_path = root / "serve.log"
    proc, port = start_server(ckpt, 8, 5.0, args.server_threads, "cpu", log=log_path)
    try:
        quiet = steady(port, robot, obs, args.queries)
        rss_before = rss_mb(proc.pid)
        stop, result = mp.Event(), mp.Queue()
        attacker = mp.Process(target=attack, args=(port, {**obs, "robot": robot}, args.attackers, stop, result))
        attacker.start()
        time.sleep(2.0)  # the flood is under way
        flood = steady(port, robot, obs, args.queries)
        stop.set()
        sent, answered = result.get(timeout=300)
        attacker.join(60)
        rss_peak = rss_mb(proc.pid, "VmHWM")
        alive = proc.poll() is None
    finally:
        proc.terminate()
        proc.wait(30)
    log = log_path.read_text(errors="replace")
    res = {
        "quiet_ms": {"p50": pct(quiet, 50), "p99": pct(quiet, 99), "max": max(quiet)},
        "flood_ms": {"p50": pct(flood, 50), "p99": pct(flood, 99), "max": max(flood)},
        "p99_ratio": pct(flood, 99) / pct(quiet, 99),
        "hostile_frames": sent,
        "hostile_answered_as_required": answered,
        "server_alive": alive,
        "rss_before_mb": rss_before,
        "rss_peak_mb": rss_peak,
        "rss_growth_mb": rss_peak - rss_before,
        "log_lines": len(log.splitlines()),
        "log_tracebacks": log.count("Traceback"),
    }
    t = table(f"a robot's round trip under {args.attackers} hostile connections ({args.config})", "", "p50 ms",
              "p99 ms", "max ms")  # fmt: skip
    for name in ("quiet", "flood"):
        d = res[f"{name}_ms"]
        t.add_row(name, f"{d['p50']:.0f}", f"{d['p99']:.0f}", f"{d['max']:.0f}")
    console.print(t)
    console.print(
        f"p99 under flood / quiet: {res['p99_ratio']:.2f}x; hostile frames {sent} ({answered} answered as required); "
        f"server alive: {alive}; RSS {rss_before:.0f} MB -> peak {rss_peak:.0f} MB (+{res['rss_growth_mb']:.0f}); "
        f"log {res['log_lines']} lines, {res['log_tracebacks']} tracebacks"
    )
    return save({"args": args_dict(args), "machine": machine(), "results": res}, args.out, console)


if __name__ == "__main__":
    main(tyro.cli(Args))
