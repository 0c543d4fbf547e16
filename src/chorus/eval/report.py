"""One report per question, regenerated from its cells: the goals up front (also as ``summary.json``),
success rates with Wilson intervals and the paper's numbers beside them, paired differences between
methods, where the episodes failed, what it cost, a chart, the ablations as labelled sections, and
links to the rollout videos. ``reports/README.md`` names the protocol and the canonical evaluation."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from chorus.eval.harness import Cell, HarnessSettings, demos_of, experiment_cells, outcomes, read_cell
from chorus.eval.methods import get_method
from chorus.eval.protocol import EVAL_VERSION, EXPERIMENTS, SEEDS, Experiment, GoalResult, Outcome
from chorus.eval.stats import bootstrap_mean, mcnemar_p, paired_bootstrap, wilson
from chorus.runtime.settings import EvalSettings, settings_key

#: The paper's numbers (real robots), for comparison.
PAPER: dict[str, dict[str, Any]] = {
    "q1": {
        "note": "CHORUS leads decentralized diffusion by 64 percentage points in mean success over the three "
        "tasks (Fig. 4; per-task bars are not given in the text)."
    },
    "q2": {
        "chorus": {"perturb_left": "8/10", "perturb_right": "9/10", "total": "17/20"},
        "wo_ws": {"perturb_left": "3/10", "perturb_right": "6/10", "total": "9/20"},
    },
    "q3": {
        "note": "Handover (App. C, Table 3): CHORUS 0.833, VLA centralized 0.611 (downsample) and 0.611 "
        "(upsample); CHORUS matches or exceeds the centralized policy on all three tasks (Fig. 6).",
        "handover": {"chorus": "0.833", "centralized_down": "0.611", "centralized_up": "0.611"},
    },
    "q4": {"three_robot_transport": {"chorus": "0.90 (9/10)"}},
}


class Results:
    """The cells of an experiment that exist, as outcomes keyed for pairing."""

    def __init__(self, exp: Experiment, s: HarnessSettings, base: EvalSettings) -> None:
        self.exp, self.s, self.base = exp, s, base
        self.cells: dict[Cell, dict[str, Any]] = {}
        for c in experiment_cells(exp, s, selected=False):
            found = read_cell(s, base, c)
            if found is not None:
                self.cells[c] = found

    def outcomes(self, task: str, method: str, variant: str, ablation: str | None = None) -> list[Outcome]:
        return [
            o
            for c, j in self.cells.items()
            if (c.task, c.method, c.variant.name) == (task, method, variant)
            and (c.ablation.name if c.ablation else None) == ablation
            for o in outcomes(j)
        ]

    def robot_stats(self, task: str, method: str, variant: str) -> list[dict[str, Any]]:
        """Every episode's per-controller stats (requests, latency, chunk-boundary jumps) in these cells."""
        return [
            r
            for c, j in self.cells.items()
            if (c.task, c.method, c.variant.name) == (task, method, variant) and c.ablation is None
            for e in j["episodes"]
            for r in e["robots"].values()
        ]

    def train_s(self, task: str, method: str) -> dict[int, float]:
        """{training seed: seconds its models took to train}, from the cells that exist."""
        return {
            c.seed: float(j["train_s"])
            for c, j in self.cells.items()
            if (c.task, c.method) == (task, method) and j.get("train_s")
        }

    def of(self, task: str, method: str) -> list[dict[str, Any]]:
        return [j for c, j in self.cells.items() if (c.task, c.method) == (task, method)]


def _rate_text(outs: list[Outcome]) -> str:
    if not outs:
        return "—"
    k, n = sum(o.success for o in outs), len(outs)
    lo, hi = wilson(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})"


def _score_text(outs: list[Outcome]) -> str:
    if not outs:
        return "—"
    m, lo, hi = bootstrap_mean([o.score for o in outs])
    return f"{m:.2f} [{lo:.2f}, {hi:.2f}]"


def _label(method: str) -> str:
    return get_method(method).label


def goals(exp: Experiment, res: Results) -> list[GoalResult]:
    def one(g: Any) -> GoalResult:
        if hasattr(g, "evaluate_stats"):
            return g.evaluate_stats(res.robot_stats, _label)
        if hasattr(g, "evaluate_cost"):
            return g.evaluate_cost(res.train_s, _label)
        return g.evaluate(res.outcomes, _label)

    return [one(g) for g in exp.goals]


def _goal_table(results: list[GoalResult]) -> list[str]:
    lines = ["| goal | measured | 95 % interval | met? | |", "|---|---|---|---|---|"]
    for g in results:
        met = "—" if g.met is None else ("yes" if g.met else "**no**")
        interval = "—" if math.isnan(g.low) else f"[{g.low:.2f}, {g.high:.2f}]"
        measured = "no cells yet" if math.isnan(g.measured) else f"{g.measured:.2f}"
        lines.append(f"| {g.goal} | {measured} | {interval} | {met} | {g.detail} |")
    return lines


def _settings_line(base: EvalSettings) -> str:
    k = settings_key(base)
    lat = k["latency"]
    return (
        f"{base.episodes} rollouts per cell ({base.distractor_episodes} with distractors), scenes from seed "
        f"{base.seed} (clean) and {base.distractor_seed} (distractors), paired across methods; sampling noise "
        f"scale {base.noise_scale:g}; gripper dead band {base.gripper_open_below:g}; chunk execution "
        f"{'the task' + chr(39) + 's' if base.execution_s is None else f'{base.execution_s:g} s'}; latency "
        f"{lat['inference_ms']:g} ms modelled inference"
        + (f" + network {lat['network_ms']}" if lat["network_ms"] else "")
        + (f" ± {lat['jitter_ms']:g} ms jitter" if lat["jitter_ms"] else "")
        + ("; wall-clock time" if base.realtime else "; simulated time")
        + (f"; chunks stitched by {base.stitch}" + (f" over {base.blend_s:g} s" if base.blend_s else "")
           if base.stitch != "none" else "")
        + (f"; start delays {k['start_delay_s']} s" if base.start_delay_s else "")
        + (f"; {base.latency.stall_robot}'s link down {base.latency.stall_s:g} s from {base.latency.stall_at_s:g} s"
           if base.latency.stall_s else "")
        + (f"; scripted {sorted(base.scripted)}" if base.scripted else "")
        + (f"; cameras blanked for {k['blind']}" if base.blind else "")
    )  # fmt: skip


def _differing(base: EvalSettings) -> list[str]:
    """The settings (``latency.`` ones prefixed) in which ``base`` is not the library's defaults."""
    k, d = settings_key(base), settings_key(EvalSettings())
    differ = [n for n in k if n != "latency" and k[n] != d.get(n)]
    return differ + [f"latency.{n}" for n in k["latency"] if k["latency"][n] != d["latency"].get(n)]


def _own_bases(exp: Experiment) -> dict[str, list[str]]:
    """base -> the labels of the experiment's methods that finetune it instead of the harness's base."""
    out: dict[str, list[str]] = {}
    for m in map(get_method, exp.methods):
        if m.base:
            out.setdefault(m.base, []).append(m.label)
    return out


def _settings_label(base: EvalSettings) -> str:
    """``the library's defaults``, or which settings differ from them (a report never calls a
    non-canonical evaluation canonical)."""
    differ = _differing(base)
    return (
        "the library's defaults" if not differ else "not the library's defaults: " + ", ".join(f"`{n}`" for n in differ)
    )


def write_report(exp: Experiment, s: HarnessSettings, base: EvalSettings) -> Path:
    out = s.reports / exp.name
    out.mkdir(parents=True, exist_ok=True)
    res = Results(exp, s, base)
    gs = goals(exp, res)
    (out / "summary.json").write_text(json.dumps([g.to_json() for g in gs], indent=2) + "\n")
    done = {(c.task, c.method) for c in res.cells}
    n_cells = len(experiment_cells(exp, s, selected=False))
    per_robot = [m.label for m in map(get_method, exp.methods) if m.steps_per == "robot"]
    lines = [f"# {exp.name.upper()}: {exp.question}", ""]
    lines += ["## Goals", "", *_goal_table(gs), ""]
    lines += [
        f"Cells: {len(res.cells)} of {n_cells} evaluated. Success is the task's full success, with Wilson 95 % "
        "intervals; the half-credit score (the paper's scale) is beside it with a bootstrap interval; "
        "differences are paired over (training seed, scene) with an exact McNemar test.",
        "",
        "## Setup",
        "",
        f"- evaluation (`EvalSettings`, {_settings_label(base)}): {_settings_line(base)}",
        f"- training: LoRA on `{s.budget.base}`"
        + "".join(f" ({', '.join(labels)} on `{b}`)" for b, labels in _own_bases(exp).items())
        + f", {s.budget.steps} steps per VLA policy"
        + (f" ({', '.join(per_robot)}: {s.budget.steps} per robot, times the team's size)" if per_robot else "")
        + (
            f", {s.budget.diffusion_steps} diffusion steps per team (split over its robots)"
            if "diffusion" in exp.methods
            else ""
        )
        + f"; {s.seeds} training seeds (protocol: {SEEDS}); demonstrations "
        + ", ".join(f"{t} {demos_of(s, t)}" for t in exp.tasks),
        f"- command: `chorus experiment {exp.name}` (cached cells are reused; rerun to continue; evaluation "
        f"code version {EVAL_VERSION})",
        "",
        "## Results",
        "",
    ]
    if exp.name == "q2":
        lines += _perturbation_table(exp, res)
    elif len(exp.variants) > 1:
        lines += [*_sweep_table(exp, res), "", *_boundary_table(exp, res)]
    else:
        lines += _score_table(exp, res)
    if "note" in PAPER.get(exp.name, {}):
        lines += ["", f"Paper: {PAPER[exp.name]['note']}"]
    lines += ["", *_differences(exp, res), "", *_outcome_lines(exp, res), "", *_cost_table(exp, res, done)]
    chart = _chart(exp, res, out)
    if chart is not None:
        lines += ["", f"![{exp.name}]({chart.name})"]
    for a in exp.ablations if s.ablations else ():
        lines += ["", f"## Ablation: {a.label}", "", "Same models and scenes, one setting changed "
                  f"({', '.join(f'`{k}={v}`' for k, v in a.changes)}).", "",
                  "| task | method | canonical | ablation |", "|---|---|---|---|"]  # fmt: skip
        for task in exp.tasks:
            for m in a.methods:
                canon = res.outcomes(task, m, exp.variants[0].name)
                abl = res.outcomes(task, m, exp.variants[0].name, a.name)
                lines.append(f"| {task} | {_label(m)} | {_rate_text(canon)} | {_rate_text(abl)} |")
    videos = sorted({Path(j["video"]) for j in res.cells.values() if j.get("video")})
    videos = [v for v in videos if v.is_file() and s.reports in v.parents]
    if videos:
        lines += ["", "## Videos", "", "First rollout of the canonical cells (overview | each robot's own views):"]
        lines += [f"- [{v.stem}](../videos/{v.name})" for v in videos]
    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report


def _score_table(exp: Experiment, res: Results) -> list[str]:
    paper = PAPER.get(exp.name, {})
    head = "| task | method | success | half-credit score | paper |"
    lines = [head, "|---|---|---|---|---|"]
    for task in exp.tasks:
        for m in exp.methods:
            if not exp.runs(task, m):
                continue
            outs = res.outcomes(task, m, exp.variants[0].name)
            ref = paper.get(task, {}).get(m, "")
            lines.append(f"| {task} | {_label(m)} | {_rate_text(outs)} | {_score_text(outs)} | {ref} |")
    return lines


def _sweep_table(exp: Experiment, res: Results) -> list[str]:
    """One row per condition: each method's success and CHORUS minus each other method, paired."""
    lines = []
    for task in exp.tasks:
        others = [m for m in exp.methods if m != "chorus" and exp.runs(task, m)]
        head = ["condition", *(_label(m) for m in exp.methods)]
        head += [f"CHORUS − {_label(m)} [95 %], McNemar p" for m in others]
        lines += [f"{task}:", "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
        for v in exp.variants:
            row = [v.label or v.name]
            row += [_rate_text(res.outcomes(task, m, v.name)) if v.runs(m) else "" for m in exp.methods]
            a = {(o.seed, o.scene): o for o in res.outcomes(task, "chorus", v.name)}
            for m in others:
                b = {(o.seed, o.scene): o for o in res.outcomes(task, m, v.name)} if v.runs(m) else {}
                common = sorted(set(a) & set(b))
                if not common:
                    row.append("")
                    continue
                sa, sb = [float(a[k].success) for k in common], [float(b[k].success) for k in common]
                d, lo, hi = paired_bootstrap(sa, sb)
                n01 = sum(1 for x, y in zip(sa, sb, strict=True) if x and not y)
                n10 = sum(1 for x, y in zip(sa, sb, strict=True) if y and not x)
                row.append(f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}], p = {mcnemar_p(n01, n10):.3g}")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return lines


def _boundary_table(exp: Experiment, res: Results) -> list[str]:
    """Chunk-boundary jumps per condition (CHORUS): the commanded position's change on the tick a new
    chunk takes over, and its second difference there, as fractions of each dim's range (the largest
    over the arm's dims), against the median change on every other tick."""
    import numpy as np

    lines = ["Chunk boundaries (CHORUS; commanded position as a fraction of each dim's range, the largest "
             "arm dim; median [90th percentile] over every robot's switches):", "",
             "| condition | switches | jump at a switch | acceleration at a switch | change on other ticks |",
             "|---|---|---|---|---|"]  # fmt: skip
    any_row = False
    for task in exp.tasks:
        for v in exp.variants:
            stats = res.robot_stats(task, "chorus", v.name)
            jumps = [x for r in stats for x in r.get("switch_jump", [])]
            accel = [x for r in stats for x in r.get("switch_accel", [])]
            other = [x for r in stats for x in r.get("other_jump", [])]
            if not jumps:
                continue
            any_row = True
            lines.append(
                f"| {v.label or v.name} | {len(jumps)} | {np.median(jumps):.4f} [{np.percentile(jumps, 90):.4f}] | "
                f"{np.median(accel):.4f} [{np.percentile(accel, 90):.4f}] | {np.median(other):.4f} |"
            )
    return lines if any_row else []


def _perturbation_table(exp: Experiment, res: Results) -> list[str]:
    task = exp.tasks[0]
    paper = PAPER["q2"]
    cited = [m for m in exp.methods if m in paper]  # the paper's numbers, where it has the method
    lines = ["| | " + " | ".join(_label(m) for m in exp.methods) + " | paper: "
             + " | paper: ".join(_label(m) for m in cited) + " |"]  # fmt: skip
    lines.append("|---" * (len(exp.methods) + len(cited) + 1) + "|")
    for v in exp.variants:
        row = [v.name.replace("perturb_", "").capitalize() + " perturb"]
        row += [_rate_text(res.outcomes(task, m, v.name)) for m in exp.methods]
        row += [paper[m][v.name] for m in cited]
        lines.append("| " + " | ".join(row) + " |")
    total = ["Total"] + [
        _rate_text([o for v in exp.variants for o in res.outcomes(task, m, v.name)]) for m in exp.methods
    ]
    total += [paper[m]["total"] for m in cited]
    lines.append("| " + " | ".join(total) + " |")
    lines += ["", "Recovered (success) = the Kinova (policy) holds the book and the scripted YAM let go."]
    return lines


def _differences(exp: Experiment, res: Results) -> list[str]:
    """Every method against CHORUS on each task, then the experiment's own pairs: paired over (variant,
    seed, scene)."""
    lines = [
        "Paired differences in success (the first method minus the second, same seeds and scenes):",
        "",
        "| task | method | against | difference [95 %] | only the first / only the second | McNemar p |",
        "|---|---|---|---|---|---|",
    ]
    pairs = [("chorus", m) for m in exp.methods if m != "chorus"] + list(exp.pairs)
    any_row = False
    for task in exp.tasks:
        for first, second in pairs:
            if not (exp.runs(task, first) and exp.runs(task, second)):
                continue
            pa = {(v.name, o.seed, o.scene): o for v in exp.variants for o in res.outcomes(task, first, v.name)}
            pb = {(v.name, o.seed, o.scene): o for v in exp.variants for o in res.outcomes(task, second, v.name)}
            common = sorted(set(pa) & set(pb))
            if not common:
                continue
            sa = [float(pa[k].success) for k in common]
            sb = [float(pb[k].success) for k in common]
            d, lo, hi = paired_bootstrap(sa, sb)
            b = sum(1 for x, y in zip(sa, sb, strict=True) if x and not y)
            c = sum(1 for x, y in zip(sa, sb, strict=True) if y and not x)
            lines.append(
                f"| {task} | {_label(first)} | {_label(second)} | {d:+.2f} [{lo:+.2f}, {hi:+.2f}] | {b} / {c} | "
                f"{mcnemar_p(b, c):.3g} |"
            )
            any_row = True
    return lines if any_row else []


def _count(event: str, episodes: list[dict[str, Any]]) -> int:
    return sum(bool(e["outcome"].get(event)) for e in episodes)


def _per_seed(event: str, seeds: list[list[dict[str, Any]]]) -> str:
    """The event's count in each training seed's episodes, as ' (a + b)'; empty for a single seed."""
    return f" ({' + '.join(str(_count(event, eps)) for eps in seeds)})" if len(seeds) > 1 else ""


def _event(event: str, seeds: list[list[dict[str, Any]]]) -> str:
    """'event n/m (a + b)' over the episodes that record it (a cell evaluated before a task tracked the
    event is left out of its count, not counted as never seeing it)."""
    recorded = [r for r in ([e for e in eps if event in e["outcome"]] for eps in seeds) if r]
    eps = [e for r in recorded for e in r]
    return f"{event} {_count(event, eps)}/{len(eps)}{_per_seed(event, recorded)}"


def _outcome_lines(exp: Experiment, res: Results) -> list[str]:
    """How often each scored event happened, per (task, method): where the episodes failed."""
    lines = [
        "Events per rollout (canonical cells; in how many episodes each happened, and per training seed):",
        "",
    ]
    for task in exp.tasks:
        for m in exp.methods:
            by_seed: dict[int, list[dict[str, Any]]] = {}
            for c, j in res.cells.items():
                if (c.task, c.method) == (task, m) and c.ablation is None:
                    by_seed.setdefault(c.seed, []).extend(j["episodes"])
            seeds = [by_seed[sd] for sd in sorted(by_seed)]
            eps = [e for episodes in seeds for e in episodes]
            if not eps:
                continue
            keys = sorted({k for e in eps for k in e["outcome"]})
            frac = ", ".join(_event(k, seeds) for k in keys)
            lines.append(f"- {task}, {_label(m)}: {frac}")
    return lines


def _cost_table(exp: Experiment, res: Results, done: set[tuple[str, str]]) -> list[str]:
    lines = ["| task | method | seeds done | train (min, all seeds) | eval (min, all cells) |", "|---|---|---|---|---|"]
    for task in exp.tasks:
        for m in exp.methods:
            if not exp.runs(task, m):
                continue
            cs = res.of(task, m)
            lines.append(
                f"| {task} | {_label(m)} | {len({j['seed'] for j in cs})}/{res.s.seeds} | "
                f"{sum(res.train_s(task, m).values()) / 60:.1f} | "
                f"{sum(j.get('eval_s') or 0.0 for j in cs) / 60:.1f} |"
            )
    return lines


def _chart(exp: Experiment, res: Results, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = [(t, v.name) for t in exp.tasks for v in exp.variants]
    designed = {(t, v.name, m) for t in exp.tasks for v in exp.variants for m in exp.methods if v.runs(m)}
    data = {}
    for m in exp.methods:
        vals = []
        for t, v in groups:
            if (t, v, m) not in designed:  # not part of the design: no bar, no "not run"
                vals.append((float("nan"), float("nan"), float("nan"), -1))
                continue
            outs = res.outcomes(t, m, v) if exp.runs(t, m) else []
            k, n = sum(o.success for o in outs), len(outs)
            lo, hi = wilson(k, n)
            vals.append((k / n if n else 0.0, lo if n else 0.0, hi if n else 0.0, n))
        data[m] = vals
    if not any(v[3] > 0 for vals in data.values() for v in vals):
        return None
    fig, ax = plt.subplots(figsize=(max(4.0, 1.8 * len(groups) + 1), 3.2))
    width = 0.8 / len(exp.methods)
    x = np.arange(len(groups))
    for i, m in enumerate(exp.methods):
        rates = np.array([v[0] for v in data[m]])
        err = np.array([[v[0] - v[1] for v in data[m]], [v[2] - v[0] for v in data[m]]])  # (2, groups)
        ax.bar(x + i * width, rates, width, yerr=err, capsize=3, label=_label(m))
        for j, v in enumerate(data[m]):
            if v[3] == 0:  # not evaluated yet: say so rather than draw what reads as a zero
                ax.text(x[j] + i * width, 0.02, "not run", rotation=90, ha="center", va="bottom", fontsize=6)
    ax.set_xticks(x + width * (len(exp.methods) - 1) / 2)
    ax.set_xticklabels([t if len(exp.variants) == 1 else f"{t}\n{v}" for t, v in groups], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (Wilson 95 %)")
    ax.set_title(exp.question, fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"{exp.name}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_index(s: HarnessSettings, base: EvalSettings) -> Path:
    """reports/README.md: the protocol, the canonical evaluation, and each question's goals so far."""
    lines = [
        "# Reports",
        "",
        "Generated by `chorus experiment q1|q2|q3|q4|async|table1|all` from the cells in `cache/` (one JSON per "
        "evaluated cell, holding the key it is hashed from). Do not edit by hand: rerun the command.",
        "",
        "## The protocol (`chorus.eval.protocol`)",
        "",
        f"- {SEEDS} training seeds per (task, method); every method of a task is evaluated on the same scenes.",
        f"- The canonical evaluation is `EvalSettings()`, the library's defaults: {_settings_line(EvalSettings())}."
        + (f" These ran with {_settings_label(base)}: {_settings_line(base)}." if _differing(base) else ""),
        "- Success is full task success, with Wilson 95 % intervals; differences are paired over (seed, scene), "
        "with a bootstrap interval and an exact McNemar test. Half-credit scores are given beside.",
        "- An ablation of a setting is a labelled section of its question's report, on the same models and scenes.",
        "- Every cell is keyed by a hash of its task and demonstrator revision, demonstrations, method and budget, "
        "training seed, evaluation settings and evaluation code version; a change never reuses an old cell.",
        "",
        "## Questions",
        "",
    ]
    for name, exp in EXPERIMENTS.items():
        res = Results(exp, s, base)
        gs = goals(exp, res)
        met = sum(1 for g in gs if g.met)
        known = sum(1 for g in gs if g.met is not None)
        if not (s.reports / name / "report.md").is_file():
            lines.append(f"- {name.upper()}: {exp.question} — not run yet (`chorus experiment {name}`)")
            continue
        lines.append(f"- [{name.upper()}]({name}/report.md): {exp.question} — goals met {met}/{len(gs)}"
                     + (f" ({len(gs) - known} not evaluated yet)" if known < len(gs) else ""))  # fmt: skip
    table1 = "parameters and context length as the team grows"
    lines += [f"- [Table 1](table1/report.md): {table1}" if (s.reports / "table1" / "report.md").is_file()
              else f"- Table 1: {table1} — not run yet (`chorus experiment table1`)", ""]  # fmt: skip
    path = s.reports / "README.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
