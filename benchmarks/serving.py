"""Serving cost: robots batched on one server versus served one after another; decentralized versus
centralized context length and latency (the paper's Table 1, measured).

    python benchmarks/serving.py [--config pi05_tiny] [--robots 1 2 3 4 8] [--rounds 40] [--threads 2]
                                 [--device cpu] [--out benchmarks/results/serving.json]

1. A checkpoint of ``--config`` with random weights (two robots' embodiments, two cameras each) is served
   by ``chorus serve`` in its own process over loopback websockets. N robots (one client and thread
   each) query at the same instant, ``rounds`` times; each query's round trip is timed at the robot.
   Once with micro-batching (``max_batch`` = 8), once with ``max_batch`` = 1 (queries served one after
   another). p50/p99 over all queries. Against them, the same N queries through ``Policy.infer_batch`` in
   this process (the whole input and output pipeline and the forward, no server; on the torch thread,
   ``chorus.compute``), interleaved round by round: served ÷ in-process is what serving adds.
2. Real-time chunking's cost: the same N queries through ``Policy.infer_batch`` plain and with a running
   chunk to inpaint (``prev_actions`` of H - 10 actions, ``delay`` 3; guidance takes a vector-Jacobian
   product through the action expert at every sampling step), interleaved, ``rounds`` times.
3. Context length and one query's latency, N = 1..8 robots with two cameras each: decentralized (one
   query per robot, batched: the context stays one robot's) versus centralized (one query holding every
   robot's cameras and state: the context grows with N). Parameters: one shared model for CHORUS and the
   centralized policy, N models for per-robot policies without weight sharing. Full-size pi05 FLOPs per
   query are analytic. Prints tables and writes JSON.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from chorus_client import PolicyClient
from rich.console import Console

from chorus import compute
from chorus.models.config import get_model_config
from chorus.models.flops import count_parameters, query_cost
from chorus.models.pi05.model import Observation, Pi05Model
from chorus.policy import Policy, Query
from chorus.training.presets import get_preset
from chorus.training.trainer import train
from common import args_dict, machine, median_ms, save, table


@dataclass(frozen=True)
class Args:
    config: str = "pi05_tiny"
    robots: tuple[int, ...] = (1, 2, 3, 4, 8)
    rounds: int = 40  # simultaneous queries per robot count
    repeats: int = 5  # for the single-forward latencies (median)
    threads: int = 2
    device: str = "cpu"
    window_ms: float = 5.0
    out: Path = Path("benchmarks/results/serving.json")


def make_checkpoint(config: str, root: Path) -> Path:
    """One optimizer step of ``config`` on the generated toy team (64 px): random-ish weights, real layout."""
    cfg = get_preset("debug").replace(
        exp_name="bench", runs_dir=str(root), model=config, num_steps=1, save_every=1, val_every=0, batch_size=2
    )
    cfg = cfg.replace(data=cfg.data.__class__(synthetic=True, image_hw=(64, 64), num_workers=0, val_fraction=0.0))
    return train(cfg, show_progress=False).checkpoint


def obs_for(policy: Policy, robot: str, rng: np.random.Generator) -> dict:
    spec = policy.robots[robot].spec
    return {
        "images": {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras},
        "state": rng.normal(size=spec.state_dim).astype(np.float32),
    }


def start_server(
    ckpt: Path, max_batch: int, window_ms: float, threads: int, device: str, log: Path | None = None
) -> tuple[subprocess.Popen, int]:
    """`chorus serve` in its own process, as deployed (clients in this process never share its GIL);
    its log goes to ``log`` (default: nowhere)."""
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, "-m", "chorus.cli", "serve", str(ckpt), "--port", str(port), "--max-batch", str(max_batch),
           "--window-ms", str(window_ms), "--device", device]  # fmt: skip
    if log is None:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    else:
        with log.open("wb") as f:
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=f)
    for _ in range(600):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                if r.status == 200:
                    return proc, port
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("the server did not come up")


def round_trips(
    ckpt: Path, policy: Policy, n: int, rounds: int, max_batch: int, args: Args
) -> tuple[list[float], list[float]]:
    """ms per served query (N robots asking at once, each timed at its robot) and, interleaved round by
    round with them while the server idles, ms per ``Policy.infer_batch`` of the same N queries in this
    process (the whole pipeline and the forward, on the torch thread)."""
    proc, port = start_server(ckpt, max_batch, args.window_ms, args.threads, args.device)
    names = [list(policy.robots)[i % len(policy.robots)] for i in range(n)]
    clients = [PolicyClient("127.0.0.1", port, robot=r) for r in names]
    rng = np.random.default_rng(0)
    obs = [obs_for(policy, r, rng) for r in names]
    queries = [Query(r, o) for r, o in zip(names, obs, strict=True)]
    for _ in range(3):
        for c, o in zip(clients, obs, strict=True):
            c.infer(o)  # warm-up
        compute.run(policy.infer_batch, queries)
    served: list[float] = []
    local: list[float] = []
    lock = threading.Lock()
    for _ in range(rounds):
        barrier = threading.Barrier(n)

        def one(i: int, barrier: threading.Barrier = barrier) -> None:
            barrier.wait()
            t = time.perf_counter()
            clients[i].infer(obs[i])
            with lock:
                served.append((time.perf_counter() - t) * 1e3)

        ts = [threading.Thread(target=one, args=(i,)) for i in range(n)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        t0 = time.perf_counter()
        compute.run(policy.infer_batch, queries)
        local.append((time.perf_counter() - t0) * 1e3)
    for c in clients:
        c.close()
    proc.terminate()
    proc.wait(30)
    return served, local


def stitch_cost(policy: Policy, n: int, rounds: int) -> dict[str, float]:
    """ms per ``infer_batch`` of N queries without and with real-time chunking (call on the torch thread)."""
    names = [list(policy.robots)[i % len(policy.robots)] for i in range(n)]
    rng = np.random.default_rng(0)
    plain = [Query(r, obs_for(policy, r, rng)) for r in names]
    running = [policy.infer(q.robot, q.obs)[: policy.horizon - 10] for q in plain]
    rtc = [Query(q.robot, {**q.obs, "prev_actions": p, "delay": 3}) for q, p in zip(plain, running, strict=True)]
    a: list[float] = []
    b: list[float] = []
    for i in range(rounds + 2):
        for qs, out in ((plain, a), (rtc, b)):
            t = time.perf_counter()
            policy.infer_batch(qs)
            if i >= 2:  # warm-up
                out.append((time.perf_counter() - t) * 1e3)
    return {"robots": n, "plain_p50": float(np.median(a)), "rtc_p50": float(np.median(b)),
            "ratio": float(np.median(b) / np.median(a))}  # fmt: skip


def table1_rows(args: Args) -> list[dict]:
    """Context length and one query's latency, decentralized versus centralized (on the torch thread)."""
    mcfg = get_model_config(args.config)
    model = Pi05Model(mcfg).eval().to(args.device)
    params = count_parameters(mcfg)["total"]
    full = get_model_config("pi05")
    full_params = count_parameters(full)["total"]
    cams, prompt = 2, 48  # per robot: two cameras, an identity prompt with state of ~48 tokens
    table1 = []
    for n in (1, 2, 3, 4, 8):
        dec_obs = Observation.fake(mcfg, batch_size=n, slots=tuple(f"c{i}" for i in range(cams)))
        dec_obs = Observation(
            dec_obs.images, dec_obs.image_masks, dec_obs.tokens[:, :prompt], dec_obs.token_mask[:, :prompt]
        )
        cen_obs = Observation.fake(mcfg, batch_size=1, slots=tuple(f"c{i}" for i in range(cams * n)))
        cen_len = min(mcfg.max_token_len, prompt * n)
        cen_obs = Observation(
            cen_obs.images, cen_obs.image_masks, cen_obs.tokens[:, :cen_len], cen_obs.token_mask[:, :cen_len]
        )
        dec_ms = median_ms(lambda o=dec_obs: model.sample_actions(o), args.repeats)
        cen_ms = median_ms(lambda o=cen_obs: model.sample_actions(o), args.repeats)
        dec_ctx = cams * mcfg.vision.num_tokens + prompt + mcfg.action_horizon
        cen_ctx = cams * n * mcfg.vision.num_tokens + cen_len + mcfg.action_horizon
        table1.append(
            {
                "robots": n,
                "params_chorus": params,
                "params_centralized": params,
                "params_per_robot_no_ws": n * params,
                "pi05_params_chorus": full_params,
                "pi05_params_per_robot_no_ws": n * full_params,
                "context_decentralized": dec_ctx,
                "context_centralized": cen_ctx,
                "ms_decentralized_batch_of_n": dec_ms,
                "ms_centralized_one_query": cen_ms,
                "pi05_tflop_decentralized_per_robot": query_cost(full, cameras=cams, prompt_tokens=200).total / 1e12,
                "pi05_tflop_centralized": query_cost(full, cameras=cams * n, prompt_tokens=200).total / 1e12,
            }
        )
    return table1


def main(args: Args) -> dict:
    compute.run(torch.set_num_threads, args.threads)
    console = Console()
    ckpt = compute.run(make_checkpoint, args.config, Path(tempfile.mkdtemp(prefix="chorus_bench_serve_")))
    policy = compute.run(Policy.load, ckpt, device=args.device)
    rows = []
    for n in args.robots:
        b, p = round_trips(ckpt, policy, n, args.rounds, 8, args)
        s, _ = round_trips(ckpt, policy, n, args.rounds, 1, args)
        rows.append(
            {
                "robots": n,
                "batched_p50": float(np.percentile(b, 50)),
                "batched_p99": float(np.percentile(b, 99)),
                "sequential_p50": float(np.percentile(s, 50)),
                "sequential_p99": float(np.percentile(s, 99)),
                "in_process_p50": float(np.percentile(p, 50)),
                "served_over_in_process": float(np.percentile(b, 50) / np.percentile(p, 50)),
            }
        )
    one = rows[0]["batched_p50"] if rows[0]["robots"] == 1 else float("nan")
    t1 = table(
        f"{args.config} served on {args.device}: round trip per query (ms), N robots at once",
        "N",
        "batched p50",
        "batched p99",
        "one after another p50",
        "one after another p99",
        "batched p50 / N=1",
        "in-process p50",
        "served ÷ in-process",
    )
    for r in rows:
        t1.add_row(
            str(r["robots"]),
            f"{r['batched_p50']:.1f}",
            f"{r['batched_p99']:.1f}",
            f"{r['sequential_p50']:.1f}",
            f"{r['sequential_p99']:.1f}",
            f"{r['batched_p50'] / one:.2f}",
            f"{r['in_process_p50']:.1f}",
            f"{r['served_over_in_process']:.2f}",
        )
    console.print(t1)

    # ---------------------------------------------------------------- Table 1: decentralized vs centralized
    stitch = [compute.run(stitch_cost, policy, n, args.rounds) for n in sorted({args.robots[0], args.robots[-1]})]
    t3 = table(f"{args.config}: real-time chunking's cost per batch (ms, in-process)", "N", "plain p50", "rtc p50",
               "rtc ÷ plain")  # fmt: skip
    for r in stitch:
        t3.add_row(str(r["robots"]), f"{r['plain_p50']:.1f}", f"{r['rtc_p50']:.1f}", f"{r['ratio']:.2f}")
    console.print(t3)
    table1 = compute.run(table1_rows, args)
    t2 = table(
        f"Table 1, measured ({args.config}, {args.device}) with pi05 analytic",
        "N",
        "context dec.",
        "context cen.",
        "ms dec. (N batched)",
        "ms cen. (1 query)",
        "params CHORUS",
        "params w/o WS",
        "pi05 TFLOP dec./robot",
        "pi05 TFLOP cen.",
    )
    for r in table1:
        t2.add_row(
            str(r["robots"]),
            str(r["context_decentralized"]),
            str(r["context_centralized"]),
            f"{r['ms_decentralized_batch_of_n']:.1f}",
            f"{r['ms_centralized_one_query']:.1f}",
            f"{r['pi05_params_chorus'] / 1e9:.2f}B",
            f"{r['pi05_params_per_robot_no_ws'] / 1e9:.2f}B",
            f"{r['pi05_tflop_decentralized_per_robot']:.1f}",
            f"{r['pi05_tflop_centralized']:.1f}",
        )
    console.print(t2)
    return save(
        {
            "benchmark": "serving",
            "machine": machine(),
            "args": args_dict(args),
            "round_trip_ms": rows,
            "stitch_cost_ms": stitch,
            "table1": table1,
        },
        args.out,
        console,
    )


if __name__ == "__main__":
    main(tyro.cli(Args))
