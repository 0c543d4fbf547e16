"""Table 1, measured: parameters and context length as the team grows.

For a team of N robots: CHORUS deploys one set of weights and each robot's query holds only its own
cameras and prompt (context C); CHORUS w/o WS deploys N sets; a centralized VLA deploys one set but its
query holds every robot's cameras, states and identities. Context = image tokens of the cameras in the
query + prompt tokens (identity, task, discretized state) as the model's own tokenizer produces them,
+ the action tokens. Teams: the simulated tasks (N = 2, 3) and larger teams built from their robots.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from chorus.data.team import identity_prompt, team_prompt
from chorus.models.config import get_model_config
from chorus.models.flops import count_parameters
from chorus.models.inputs import make_tokenizer
from chorus.models.tokenizer import tokenize
from chorus.sim.tasks import get_task

PAPER = {"params": {"centralized": "3B", "wo_ws": "N x 3B", "chorus": "3B"}, "context": "C vs N*C"}


def _team(n: int) -> tuple[str, list[tuple[Any, str]]]:
    """(task text, [(spec, role)]) of an N-robot team: a simulated task's, or the three-robot team's robots repeated."""
    task = get_task("handover" if n == 2 else "three_robot_transport")
    placements = task.robots()
    roles = task.roles()
    members = [(p.spec, roles[p.name]) for p in placements]
    while len(members) < n:
        members.append(members[len(members) % len(placements)])
    return task.task_text, members[:n]


def context_tokens(config_name: str, n: int) -> dict[str, int]:
    cfg = get_model_config(config_name)
    tok = make_tokenizer(get_model_config("pi05_tiny"))  # file-free; pi05's SentencePiece is not shipped
    text, members = _team(n)
    per_robot = []
    for spec, role in members:
        state = np.zeros(spec.state_dim)
        _, mask = tokenize(tok, team_prompt(identity_prompt(spec, role), text), state, max_len=4096)
        per_robot.append(int(mask.sum()) + len(spec.cameras) * cfg.vision.num_tokens + cfg.action_horizon)
    joint = " ".join(identity_prompt(spec, role) for spec, role in members)
    state = np.zeros(sum(spec.state_dim for spec, _ in members))
    _, mask = tokenize(tok, team_prompt(joint, text), state, max_len=4096)
    cams = sum(len(spec.cameras) for spec, _ in members)
    return {
        "decentralized_max": max(per_robot),
        "centralized": int(mask.sum()) + cams * cfg.vision.num_tokens + cfg.action_horizon,
    }


def measure(ns: tuple[int, ...] = (2, 3, 4, 8)) -> list[dict[str, Any]]:
    from chorus.models.pi05 import Pi05Model

    tiny_params = sum(p.numel() for p in Pi05Model(get_model_config("pi05_tiny")).parameters())
    pi05_params = count_parameters(get_model_config("pi05"))["total"]
    rows = []
    for n in ns:
        ctx_tiny, ctx_pi05 = context_tokens("pi05_tiny", n), context_tokens("pi05", n)
        rows.append(
            {
                "robots": n,
                "params": {
                    "pi05": {"centralized": pi05_params, "wo_ws": n * pi05_params, "chorus": pi05_params},
                    "pi05_tiny": {"centralized": tiny_params, "wo_ws": n * tiny_params, "chorus": tiny_params},
                },
                "context": {"pi05": ctx_pi05, "pi05_tiny": ctx_tiny},
            }
        )
    return rows


def write_table1(out: Path) -> Path:
    rows = measure()
    out.mkdir(parents=True, exist_ok=True)
    (out / "table1.json").write_text(json.dumps(rows, indent=2) + "\n")
    c2 = next(r for r in rows if r["robots"] == 2)["context"]["pi05"]["decentralized_max"]

    def b(x: int) -> str:
        return f"{x / 1e9:.2f} B"

    lines = [
        "# Table 1: parameters and context as the team grows (measured)",
        "",
        "Parameters of the deployed weights (π0.5 from its configuration, every weight counted; the tiny "
        "model instantiated and counted) and the longest query context in tokens (cameras × image tokens + "
        "prompt tokens from the model's tokenizer + 50 action tokens). Teams: N = 2 the handover pair, N = 3 "
        "the three-robot team, N > 3 the three-robot team's robots repeated. Command: `chorus experiment table1`.",
        "",
        "| N | params: VLA centralized | params: CHORUS (w/o WS) | params: CHORUS | context: VLA centralized | "
        "context: CHORUS (w/o WS) | context: CHORUS |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p, c = r["params"]["pi05"], r["context"]["pi05"]
        lines.append(
            f"| {r['robots']} | {b(p['centralized'])} | {b(p['wo_ws'])} | **{b(p['chorus'])}** | "
            f"{c['centralized']} ({c['centralized'] / c2:.2f} C) | {c['decentralized_max']} | "
            f"**{c['decentralized_max']}** |"
        )
    lines += [
        "",
        f"C = {c2} tokens (π0.5, N = 2, two 224 px cameras per robot). The paper's Table 1: parameters 3 B / "
        "6 B (N=2) / 9 B (N=3) / 3 B and context 2C, 3C / C / C. The centralized context grows by one robot's "
        "cameras and prompt per teammate; the per-robot (w/o WS) parameters by one model per robot.",
        "",
        "The tiny configuration the CPU experiments use (same structure, 64 px cameras):",
        "",
        "| N | params: centralized / w/o WS / CHORUS | context: centralized / CHORUS |",
        "|---|---|---|",
    ]
    for r in rows:
        p, c = r["params"]["pi05_tiny"], r["context"]["pi05_tiny"]
        lines.append(
            f"| {r['robots']} | {p['centralized'] / 1e6:.2f} M / {p['wo_ws'] / 1e6:.2f} M / {p['chorus'] / 1e6:.2f} M "
            f"| {c['centralized']} / {c['decentralized_max']} |"
        )
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report
