"""Reports of the experiment harness: tables in the paper's layout with the paper's numbers beside ours,
bar charts with 95% intervals, and links to a rollout video per method."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from chorus.experiments.harness import DEMOS, Experiment, HarnessSettings, read_cell
from chorus.experiments.methods import get_method
from chorus.runtime.rollout import mean_ci

#: The paper's numbers (real robots), for comparison.
Q1_NOTE = (
    "CHORUS leads decentralized diffusion by 64 percentage points in mean success over the three tasks "
    "(Fig. 4; per-task bars are not given in the text)."
)
Q3_NOTE = (
    "Handover (App. C, Table 3): CHORUS 0.833, VLA centralized 0.611 (downsample) and 0.611 (upsample); "
    "CHORUS matches or exceeds the centralized policy on all three tasks (Fig. 6)."
)
PAPER: dict[str, dict[str, Any]] = {
    "q1": {"note": Q1_NOTE},
    "q2": {
        "chorus": {"perturb_left": "8/10", "perturb_right": "9/10", "total": "17/20"},
        "wo_ws": {"perturb_left": "3/10", "perturb_right": "6/10", "total": "9/20"},
    },
    "q3": {"note": Q3_NOTE, "handover": {"chorus": "0.833", "centralized_down": "0.611", "centralized_up": "0.611"}},
    "q4": {"three_robot_transport": {"chorus": "0.90 (9/10)"}},
}


def cells(exp: Experiment, s: HarnessSettings, task: str, method: str, protocol: str) -> list[dict[str, Any]]:
    out = []
    for seed in range(s.seeds):
        c = read_cell(s, task, method, seed, protocol)
        if c is not None:
            out.append(c)
    return out


def pooled(cs: list[dict[str, Any]]) -> tuple[float, float, int]:
    scores = [x for c in cs for x in c["scores"]]
    if not scores:
        return float("nan"), 0.0, 0
    m, ci = mean_ci(scores)
    return m, ci, len(scores)


def _minutes(cs: list[dict[str, Any]], key: str) -> float:
    return sum((c.get(key) or 0.0) for c in cs) / 60


def write_report(exp: Experiment, s: HarnessSettings) -> Path:
    out = s.reports / exp.name
    out.mkdir(parents=True, exist_ok=True)
    protocols = [p.name for p in exp.protocols(s.rollouts)]
    lines = [f"# {exp.name.upper()}: {exp.question}", ""]
    band = (
        [
            f"- grippers: every executor sends gripper commands below {s.gripper_open_below:.0%} of their range "
            "fully open (`ChunkExecutor(open_below=...)`, a dead band)"
        ]
        if s.gripper_open_below > 0
        else []
    )
    if s.noise_scale != 1.0:
        band.append(
            f"- sampling: every policy's starting noise scaled by {s.noise_scale:g} (`--noise-scale`; 1 is the "
            "standard sampling, 0 each observation's deterministic chunk)"
        )
    lines += [
        "Simulated teams (`chorus.sim`), rollouts through the policy server: one client per robot (decentralized "
        "methods) or one client gathering the whole team's observations (centralized); scores with the paper's "
        "half credit; mean ± 95% interval over all rollouts of all seeds.",
        "",
        f"- setup: LoRA on `{s.budget.base}`, {s.budget.steps} steps per VLA policy"
        + (f", {s.budget.diffusion_steps} steps per diffusion policy" if "diffusion" in exp.methods else "")
        + f", seeds {s.seeds}, "
        f"demonstrations per task {', '.join(f'{t} {s.demos or DEMOS[t]}' for t in exp.tasks)}",
        *band,
        f"- command: `chorus experiment {exp.name} --seeds {s.seeds} --rollouts {s.rollouts} "
        f"--steps {s.budget.steps}"
        + (f" --diffusion-steps {s.budget.diffusion_steps}" if "diffusion" in exp.methods else "")
        + (f" --gripper-open-below {s.gripper_open_below:g}" if s.gripper_open_below > 0 else "")
        + (f" --noise-scale {s.noise_scale:g}" if s.noise_scale != 1.0 else "")
        + (f" --reports {s.reports}" if s.reports != Path("reports") else "")
        + "` (cached cells are reused; rerun to continue)",
        "",
    ]
    if exp.name == "q2":
        lines += _perturbation_table(exp, s)
    else:
        lines += _score_table(exp, s, protocols[0])
    if exp.name in PAPER and "note" in PAPER[exp.name]:
        lines += ["", f"Paper: {PAPER[exp.name]['note']}"]
    lines += ["", *_outcome_table(exp, s, protocols)]
    lines += ["", "| task | method | seeds done | train (min) | eval (min) |", "|---|---|---|---|---|"]
    for task in exp.tasks:
        for method in (m for m in exp.methods if exp.runs(task, m)):
            cs = [c for p in protocols for c in cells(exp, s, task, method, p)]
            lines.append(
                f"| {task} | {get_method(method).label} | {len({c['seed'] for c in cs})}/{s.seeds} | "
                f"{_minutes(cs[: s.seeds], 'train_s'):.1f} | {_minutes(cs, 'eval_s'):.1f} |"
            )
    chart = _chart(exp, s, protocols, out)
    if chart is not None:
        lines += ["", f"![{exp.name}]({chart.name})"]
    recorded = (  # the videos the reported cells recorded (seed 0), not whatever lies in the folder
        s.reports / "videos" / Path(c["video"]).name
        for task in exp.tasks
        for method in (m for m in exp.methods if exp.runs(task, m))
        for p in protocols
        for c in cells(exp, s, task, method, p)
        if c["seed"] == 0 and c.get("video")
    )
    mine = [v for v in recorded if v.is_file()]
    if mine:
        lines += ["", "Rollout videos (first rollout of each method; overview | each robot's own views):"]
        lines += [f"- [{v.stem}](../videos/{v.name})" for v in mine]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


def _outcome_table(exp: Experiment, s: HarnessSettings, protocols: list[str]) -> list[str]:
    """How often each scored event happened, per (task, method): where the episodes failed."""
    lines = ["Events per rollout (fraction of episodes in which each happened):", ""]
    for task in exp.tasks:
        for method in exp.methods:
            eps = [e for p in protocols for c in cells(exp, s, task, method, p) for e in c["episodes"]]
            if not eps:
                continue
            keys = sorted({k for e in eps for k in e["outcome"]})
            frac = ", ".join(f"{k} {sum(bool(e['outcome'].get(k)) for e in eps)}/{len(eps)}" for k in keys)
            lines.append(f"- {task}, {get_method(method).label}: {frac}")
    return lines


def _score_table(exp: Experiment, s: HarnessSettings, protocol: str) -> list[str]:
    paper = PAPER.get(exp.name, {})
    head = "| task | " + " | ".join(get_method(m).label for m in exp.methods) + " | paper |"
    lines = [head, "|---" * (len(exp.methods) + 2) + "|"]
    for task in exp.tasks:
        row = [task]
        for m in exp.methods:
            mean, ci, n = pooled(cells(exp, s, task, m, protocol))
            row.append(f"{mean:.2f} ± {ci:.2f} (n={n})" if n else ("—" if exp.runs(task, m) else "n/a"))
        ref = paper.get(task, {})
        row.append(", ".join(f"{get_method(k).label} {v}" for k, v in ref.items()) if ref else "")
        lines.append("| " + " | ".join(row) + " |")
    return lines


def _perturbation_table(exp: Experiment, s: HarnessSettings) -> list[str]:
    task = exp.tasks[0]
    paper = PAPER["q2"]
    labels = [get_method(m).label for m in exp.methods]
    lines = ["| | " + " | ".join(labels) + " | paper: " + " | paper: ".join(labels) + " |"]
    lines.append("|---" * (2 * len(exp.methods) + 1) + "|")
    totals = {m: [0, 0] for m in exp.methods}
    for p, title in (("perturb_left", "Left perturb"), ("perturb_right", "Right perturb")):
        row = [title]
        for m in exp.methods:
            cs = cells(exp, s, task, m, p)
            rec, n = sum(c["recovered"] for c in cs), sum(len(c["scores"]) for c in cs)
            totals[m][0] += rec
            totals[m][1] += n
            row.append(f"{rec}/{n}" if n else "—")
        row += [paper[m][p] for m in exp.methods]
        lines.append("| " + " | ".join(row) + " |")
    row = ["Total", *[f"{totals[m][0]}/{totals[m][1]}" if totals[m][1] else "—" for m in exp.methods]]
    row += [paper[m]["total"] for m in exp.methods]
    lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Recovered = the Kinova (policy) holds the book and the scripted YAM let go."]
    return lines


def _chart(exp: Experiment, s: HarnessSettings, protocols: list[str], out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = [(t, p) for t in exp.tasks for p in protocols]
    data = {m: [pooled(cells(exp, s, t, m, p)) for t, p in groups] for m in exp.methods}
    if not any(n for vals in data.values() for _, _, n in vals):
        return None
    fig, ax = plt.subplots(figsize=(max(4.0, 1.8 * len(groups) + 1), 3.2))
    width = 0.8 / len(exp.methods)
    x = np.arange(len(groups))
    for i, m in enumerate(exp.methods):
        means = [v[0] if v[2] else 0.0 for v in data[m]]
        cis = [v[1] for v in data[m]]
        ax.bar(x + i * width, means, width, yerr=cis, capsize=3, label=get_method(m).label)
    ax.set_xticks(x + width * (len(exp.methods) - 1) / 2)
    ax.set_xticklabels([t if len(protocols) == 1 else f"{t}\n{p}" for t, p in groups], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (half credit)" if exp.name != "q2" else "recovered fraction")
    ax.set_title(exp.question, fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"{exp.name}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
