"""Why a process's torch work runs on one thread (`chorus.compute`): a query's forward, timed on the
thread that runs it, when one thread does all the torch work versus when a second one has too.

    python benchmarks/torch_thread.py [--config pi05_tiny] [--repeats 20] [--trials 3] [--threads 2]
                                      [--out benchmarks/results/torch_thread.json]

Each condition runs in a fresh process (what the slowdown depends on is the process's history), the
conditions alternate, ``trials`` times each:
  * ``one thread``: the model is built and run on the main thread;
  * ``built on main, run on a worker``: as a server did before `chorus.compute` (load on the main
    thread, batches on an executor thread);
  * ``torch thread``: built and run through ``chorus.compute.run``, as the server, the evaluation and
    the experiment harness now do.
Prints the median ms per query (``sample_actions`` of one observation, two cameras) per condition and
the ratio to ``one thread``, and writes JSON.
"""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from rich.console import Console

from common import args_dict, machine, median_ms, save, table

CONDITIONS = ("one thread", "built on main, run on a worker", "torch thread")


@dataclass(frozen=True)
class Args:
    config: str = "pi05_tiny"
    repeats: int = 20  # timed queries per process (median)
    trials: int = 3  # fresh processes per condition
    threads: int = 2  # torch intra-op threads
    out: Path = Path("benchmarks/results/torch_thread.json")
    child: str = ""  # internal: run one condition and print its median ms


def _child(args: Args) -> None:
    import torch

    from chorus import compute
    from chorus.models import Pi05Model, get_model_config
    from chorus.models.pi05.model import Observation

    def build():
        torch.set_num_threads(args.threads)
        cfg = get_model_config(args.config)
        model = Pi05Model(cfg).eval()
        obs = Observation.fake(cfg, batch_size=1, slots=("c0", "c1"))
        with torch.no_grad():
            model.sample_actions(obs)  # warm-up: this thread has run torch
        return model, obs

    def timed(model, obs) -> float:
        torch.set_num_threads(args.threads)
        with torch.no_grad():
            return median_ms(lambda: model.sample_actions(obs), args.repeats)

    if args.child == CONDITIONS[0]:
        ms = timed(*build())
    elif args.child == CONDITIONS[1]:
        ms = ThreadPoolExecutor(1).submit(timed, *build()).result()
    else:
        ms = compute.run(lambda: timed(*build()))
    print(json.dumps({"ms": ms}))


def main(args: Args) -> dict:
    console = Console()
    results: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    for _ in range(args.trials):
        for cond in CONDITIONS:
            cmd = [sys.executable, __file__, "--config", args.config, "--repeats", str(args.repeats),
                   "--threads", str(args.threads), "--child", cond]  # fmt: skip
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            results[cond].append(json.loads(out.strip().splitlines()[-1])["ms"])
    base = float(np.median(results[CONDITIONS[0]]))
    t = table(
        f"{args.config}: one query's forward (ms, median of {args.trials} processes x {args.repeats} queries)",
        "condition",
        "ms",
        "per process",
        "÷ one thread",
    )
    rows = []
    for cond in CONDITIONS:
        ms = float(np.median(results[cond]))
        rows.append({"condition": cond, "ms": ms, "per_process_ms": results[cond], "ratio": ms / base})
        t.add_row(cond, f"{ms:.1f}", " ".join(f"{v:.0f}" for v in results[cond]), f"{ms / base:.2f}")
    console.print(t)
    return save({"benchmark": "torch_thread", "machine": machine(), "args": args_dict(args), "rows": rows},
                args.out, console)  # fmt: skip


if __name__ == "__main__":
    a = tyro.cli(Args)
    if a.child:
        _child(a)
    else:
        main(a)
