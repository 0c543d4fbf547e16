"""The evaluation protocol, fixed in code: what every experiment trains and evaluates, on which scenes,
with how many seeds, what counts, and the goals each report states up front.

- Scenes are paired: every method of a cell's task is evaluated on the same scenes (seeds 1000.. clean,
  2000.. with distractors, a third of the episodes), 30 per cell by default (``EvalSettings``).
- Every (task, method) is trained with ``SEEDS`` (2) training seeds; a claim that one method beats
  another rests on both.
- Success is the task's full success (score 1); the paper's half-credit score is reported beside it.
  Rates carry Wilson 95 % intervals; a difference between methods is paired over (seed, scene): its
  interval is a paired bootstrap and its test an exact McNemar test on full success.
- A cell is keyed by a hash of everything that determines it (task and its demonstrator revision,
  demonstrations, method and its budget, training seed, evaluation settings, the evaluation code's
  version), so nothing is ever reused across a change; the key is stored in the cell.
- The canonical evaluation is ``EvalSettings()`` as it is: the library's defaults. An ablation of a
  setting is evaluated on the same models and scenes and reported as a labelled section of the same
  report.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from chorus.errors import ChorusError, did_you_mean
from chorus.runtime.settings import EvalSettings, settings_key
from chorus.sim.demonstrators import Demonstrators

SEEDS = 2  # training seeds per (task, method)
#: Goes up whenever how a trained model is evaluated changes (serving, execution, scoring).
EVAL_VERSION = 4
#: Goes up whenever how a model is trained changes in a way its cache key cannot see.
TRAIN_VERSION = 1
#: Demonstrations per task (the paper collected 25-45; the three-robot count is the paper's, with the
#: Kinova's stream cut short in 16 of the 34, as its door-opening data was partly lost).
DEMOS = {"basket_lift": 60, "handover": 60, "tape_measure": 60, "three_robot_transport": 34}
SHORT_STREAMS = {"three_robot_transport": {"kinova": 16 / 34}}


def apply_changes(base: EvalSettings, changes: tuple[tuple[str, Any], ...]) -> EvalSettings:
    """``base`` with (field, value) changes. Kept hashable, so a value for ``latency`` is itself a tuple
    of (LatencyModel field, value) pairs changed on the base's latency, and a dict field's value is a
    tuple of (key, value) pairs."""
    out = {}
    for name, value in changes:
        if name == "latency":
            lat = {k: dict(v) if k == "network_ms" else v for k, v in value}
            out[name] = dataclasses.replace(base.latency, **lat)
        elif name == "start_delay_s":
            out[name] = dict(value)
        else:
            out[name] = value
    return dataclasses.replace(base, **out)


@dataclass(frozen=True)
class Variant:
    """One way a question evaluates its models: the canonical settings with these changes
    (``apply_changes``); ``methods``: only these methods are evaluated under it (default every one)."""

    name: str
    changes: tuple[tuple[str, Any], ...] = ()  # (EvalSettings field, value) pairs
    methods: tuple[str, ...] = ()
    label: str = ""

    def settings(self, base: EvalSettings) -> EvalSettings:
        return apply_changes(base, self.changes)

    def runs(self, method: str) -> bool:
        return not self.methods or method in self.methods


STANDARD = (Variant("standard"),)
#: Q2: the scripted YAM shifts the book left or right; the Kinova runs the policy (no distractors).
PERTURBATION = tuple(
    Variant(f"perturb_{side}", (("perturb", side), ("scripted", ("yam",)), ("distractor_share", 0.0)))
    for side in ("left", "right")
)


@dataclass(frozen=True)
class Ablation:
    """A setting changed on the same models and scenes: a labelled section of the report."""

    name: str
    label: str
    changes: tuple[tuple[str, Any], ...]  # (EvalSettings field, value) pairs
    methods: tuple[str, ...] = ("chorus",)


ABLATIONS = (
    Ablation("noise1", "standard sampling (noise scale 1) instead of deterministic", (("noise_scale", 1.0),)),
    Ablation("no_band", "no gripper dead band", (("gripper_open_below", 0.0),)),
)


# ------------------------------------------------------------------------------------------- outcomes
@dataclass(frozen=True)
class Outcome:
    """One rollout, keyed for pairing: training seed and scene."""

    seed: int
    scene: int
    score: float

    @property
    def success(self) -> bool:
        return self.score >= 1.0


Outcomes = Callable[[str, str, str], list[Outcome]]  # (task, method, variant) -> every rollout of its cells


@dataclass(frozen=True)
class GoalResult:
    goal: str
    measured: float
    low: float
    high: float
    met: bool | None  # None: not decided yet (no cells, or not every task's)
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        """Strict JSON: what is not measured yet is null (never NaN)."""

        def num(x: float) -> float | None:
            return None if math.isnan(x) else x

        return {"goal": self.goal, "measured": num(self.measured), "low": num(self.low), "high": num(self.high),
                "met": self.met}  # fmt: skip


def _rate(outs: list[Outcome]) -> tuple[float, float, float]:
    from chorus.eval.stats import wilson

    k, n = sum(o.success for o in outs), len(outs)
    lo, hi = wilson(k, n)
    return (k / n if n else float("nan")), lo, hi


@dataclass(frozen=True)
class AtLeast:
    """A method's success rate on a task (or its variants, pooled) is at least ``threshold``."""

    method: str
    task: str
    threshold: float
    variants: tuple[str, ...] = ("standard",)
    text: str = ""

    def evaluate(self, outcomes: Outcomes, label: Callable[[str], str]) -> GoalResult:
        outs = [o for v in self.variants for o in outcomes(self.task, self.method, v)]
        rate, lo, hi = _rate(outs)
        text = self.text or f"{label(self.method)} succeeds on {self.task} in ≥ {self.threshold:.0%} of rollouts"
        met = None if not outs else rate >= self.threshold
        return GoalResult(text, rate, lo, hi, met, f"{sum(o.success for o in outs)}/{len(outs)}")


@dataclass(frozen=True)
class Ahead:
    """Method ``a``'s success rate minus ``b``'s, paired over (variant, seed, scene) and averaged over
    ``tasks``, is at least ``margin``, and ``a`` succeeded at least once; with ``significant``, McNemar's
    p < 0.05 on the paired outcomes too."""

    a: str
    b: str
    tasks: tuple[str, ...]
    margin: float
    variants: tuple[str, ...] = ("standard",)
    text: str = ""
    significant: bool = True

    def evaluate(self, outcomes: Outcomes, label: Callable[[str], str]) -> GoalResult:
        from chorus.eval.stats import mcnemar_p, paired_bootstrap

        diffs, xa, xb, b_only, c_only, done = [], [], [], 0, 0, []
        for task in self.tasks:
            # paired over (variant, training seed, scene): variants may share scene seeds
            pa = {(v, o.seed, o.scene): o for v in self.variants for o in outcomes(task, self.a, v)}
            pb = {(v, o.seed, o.scene): o for v in self.variants for o in outcomes(task, self.b, v)}
            common = sorted(set(pa) & set(pb))
            if not common:
                continue
            done.append(task)
            sa = [float(pa[k].success) for k in common]
            sb = [float(pb[k].success) for k in common]
            diffs.append(sum(sa) / len(sa) - sum(sb) / len(sb))
            xa += sa  # pooled pairs (every task has as many: the same seeds and scenes)
            xb += sb
            b_only += sum(1 for u, w in zip(sa, sb, strict=True) if u and not w)
            c_only += sum(1 for u, w in zip(sa, sb, strict=True) if w and not u)
        scope = self.tasks[0] if len(self.tasks) == 1 else f"mean over {', '.join(self.tasks)}"
        text = self.text or (
            f"{label(self.a)} ahead of {label(self.b)} by ≥ {self.margin:.0%} ({scope})"
            if self.margin > 0
            else f"{label(self.a)} at least as good as {label(self.b)} ({scope})"
        )
        text += " (McNemar p < 0.05)" if self.significant else ""
        if not diffs:
            return GoalResult(text, float("nan"), float("nan"), float("nan"), None)
        mean = sum(diffs) / len(diffs)
        _, lo, hi = paired_bootstrap(xa, xb)
        p = mcnemar_p(b_only, c_only)
        # a tie at zero successes is no evidence that a is at least as good: it must succeed somewhere
        met = mean >= self.margin and sum(xa) > 0 and (not self.significant or p < 0.05)
        detail = f"paired over {len(xa)} rollouts, McNemar p = {p:.3g}"
        if len(done) < len(self.tasks):  # a mean over some of the tasks decides nothing yet
            return GoalResult(text, mean, lo, hi, None, f"so far {', '.join(done)} only; {detail}")
        return GoalResult(text, mean, lo, hi, met, detail)


@dataclass(frozen=True)
class HoldsUp:
    """A method's success under ``variant`` is no lower than under ``reference`` minus the half-width of
    the reference's Wilson interval (what "no lower, within the interval" can mean on 60 rollouts)."""

    method: str
    task: str
    variant: str
    reference: str = "standard"
    text: str = ""

    def evaluate(self, outcomes: Outcomes, label: Callable[[str], str]) -> GoalResult:
        got, ref = outcomes(self.task, self.method, self.variant), outcomes(self.task, self.method, self.reference)
        text = self.text or f"{label(self.method)} under {self.variant} no lower than under {self.reference}"
        if not got or not ref:
            return GoalResult(text, float("nan"), float("nan"), float("nan"), None)
        rate, lo, hi = _rate(got)
        r0, lo0, hi0 = _rate(ref)
        slack = (hi0 - lo0) / 2
        detail = f"{sum(o.success for o in got)}/{len(got)} against {sum(o.success for o in ref)}/{len(ref)}"
        return GoalResult(text, rate - r0, lo - r0, hi - r0, rate >= r0 - slack, f"{detail}; allowed −{slack:.2f}")


RobotStats = Callable[[str, str, str], list[dict[str, Any]]]  # (task, method, variant) -> per episode and robot


@dataclass(frozen=True)
class Smoother:
    """The median chunk-boundary jump (``switch_jump`` of every robot's switches, pooled) under
    ``variant`` is at most ``factor`` times that under ``reference``; measured is the ratio, with a
    bootstrap interval over the switches."""

    method: str
    task: str
    variant: str
    reference: str
    factor: float = 0.5
    text: str = ""

    def evaluate_stats(self, stats: RobotStats, label: Callable[[str], str]) -> GoalResult:
        import numpy as np

        text = self.text or (
            f"{label(self.method)}: boundary jumps under {self.variant} ≤ {self.factor:g}× {self.reference}"
        )
        a = [j for r in stats(self.task, self.method, self.variant) for j in r.get("switch_jump", [])]
        b = [j for r in stats(self.task, self.method, self.reference) for j in r.get("switch_jump", [])]
        if not a or not b:
            return GoalResult(text, float("nan"), float("nan"), float("nan"), None)
        rng = np.random.default_rng(0)
        xa, xb = np.asarray(a), np.asarray(b)
        ratio = float(np.median(xa) / max(np.median(xb), 1e-12))
        boots = [
            np.median(rng.choice(xa, len(xa))) / max(np.median(rng.choice(xb, len(xb))), 1e-12) for _ in range(2000)
        ]
        lo, hi = (float(v) for v in np.percentile(boots, [2.5, 97.5]))
        detail = (
            f"median jump {np.median(xa):.4f} vs {np.median(xb):.4f} of the range ({len(xa)} and {len(xb)} switches)"
        )
        return GoalResult(text, ratio, lo, hi, ratio <= self.factor, detail)


TrainTimes = Callable[[str, str], dict[int, float]]  # (task, method) -> {training seed: seconds}


@dataclass(frozen=True)
class SameBudget:
    """Method ``a``'s models took as long to train as ``b``'s: per (task, training seed) the ratio of
    their training wall-clock (a team's models together, as the harness timed them) is within
    ``tolerance`` of 1. Measured is the ratio of the totals, its interval the range of the per-seed
    ratios."""

    a: str
    b: str
    tasks: tuple[str, ...]
    tolerance: float = 0.2
    text: str = ""

    def evaluate_cost(self, train_s: TrainTimes, label: Callable[[str], str]) -> GoalResult:
        text = self.text or (
            f"{label(self.a)} trained for the wall-clock time of {label(self.b)} (within ±{self.tolerance:.0%})"
        )
        ratios, ta_all, tb_all, done = [], 0.0, 0.0, []
        for task in self.tasks:
            ta, tb = train_s(task, self.a), train_s(task, self.b)
            common = sorted(set(ta) & set(tb))
            if common:
                done.append(task)
            for seed in common:
                ratios.append(ta[seed] / max(tb[seed], 1e-9))
                ta_all, tb_all = ta_all + ta[seed], tb_all + tb[seed]
        if not ratios:
            return GoalResult(text, float("nan"), float("nan"), float("nan"), None)
        ratio = ta_all / max(tb_all, 1e-9)
        detail = (
            f"{ta_all / 60:.1f} min against {tb_all / 60:.1f} min over {len(ratios)} (task, seed) pairs; "
            "the interval is the range of their ratios"
        )
        met = all(abs(r - 1.0) <= self.tolerance for r in ratios)
        if len(done) < len(self.tasks):
            return GoalResult(text, ratio, min(ratios), max(ratios), None, f"so far {', '.join(done)} only; {detail}")
        return GoalResult(text, ratio, min(ratios), max(ratios), met, detail)


Goal = AtLeast | Ahead | HoldsUp | Smoother | SameBudget


@dataclass(frozen=True)
class Experiment:
    name: str
    question: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    variants: tuple[Variant, ...] = STANDARD
    only: dict[str, tuple[str, ...]] = field(default_factory=dict)  # method -> the tasks it runs on (default all)
    goals: tuple[Goal, ...] = ()
    ablations: tuple[Ablation, ...] = ()
    #: paired comparisons (a, b) reported as a minus b beside CHORUS minus every method: a question's
    #: claim read again between two of its trial methods (never a goal)
    pairs: tuple[tuple[str, str], ...] = ()

    def runs(self, task: str, method: str) -> bool:
        return task in self.only.get(method, self.tasks)


Q1_TASKS = ("basket_lift", "tape_measure", "handover")


def _net(**ms: float) -> tuple[tuple[str, Any], ...]:
    return (("latency", (("network_ms", tuple(ms.items())),)),)


#: The asynchrony sweep, on top of the canonical 50 ms inference: added round trip for one robot or
#: both, jitter, one robot's link down for a while, one robot starting late; and, for CHORUS at both
#: robots' +500 ms, the three ways of joining chunks. A centralized query waits for its latest member.
ASYNC_VARIANTS = (
    Variant("standard", label="none added"),
    Variant("kinova_250ms", _net(kinova=250.0), label="Kinova +250 ms"),
    Variant("kinova_1000ms", _net(kinova=1000.0), label="Kinova +1000 ms"),
    Variant("both_500ms", _net(kinova=500.0, arx=500.0), label="both +500 ms"),
    Variant("jitter_250ms", (("latency", (("jitter_ms", 250.0),)),), label="±250 ms jitter on every query"),
    Variant(
        "kinova_stall_2s",
        (("latency", (("stall_robot", "kinova"), ("stall_at_s", 3.0), ("stall_s", 2.0))),),
        label="Kinova's link down for 2 s from 3 s",
    ),
    Variant("kinova_late_1.5s", (("start_delay_s", (("kinova", 1.5),)),), label="Kinova starts 1.5 s late"),
    Variant(
        "both_500ms_blend",
        (*_net(kinova=500.0, arx=500.0), ("stitch", "blend"), ("blend_s", 0.5)),
        methods=("chorus",),
        label="both +500 ms, chunks cross-faded over 0.5 s",
    ),
    Variant(
        "both_500ms_rtc",
        (*_net(kinova=500.0, arx=500.0), ("stitch", "rtc")),
        methods=("chorus",),
        label="both +500 ms, real-time chunking",
    ),
)
SWEEP = tuple(v.name for v in ASYNC_VARIANTS if not v.methods and v.name != "standard")
EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            "q1",
            "Does a pretrained backbone help over a from-scratch decentralized diffusion policy?",
            Q1_TASKS,
            (
                "chorus",
                "wo_ws",
                "diffusion",
                "no_images",
                "chorus_floor",
                "chorus_rn",
                "chorus_bal",
                "chorus_sn",
                "chorus_find",
                "chorus_find_eq",
                "wo_ws_find",
                "chorus_find_eq_ww",
                "chorus_find_eq_wwf",
                "chorus_find_eq_wwfr",
                "chorus_wwfr",
            ),
            # the finding base with w/o WS's exposure, where the Kinova's share of the tuples is a third, its
            # pair without weight sharing on handover (Q2's models), and it on wandering-wrist handover demos
            # (then with retries, on tape_measure too)
            only={
                "chorus_find_eq": ("tape_measure", "handover"),
                "wo_ws_find": ("handover",),
                "chorus_find_eq_ww": ("handover",),
                "chorus_find_eq_wwf": ("handover",),
                "chorus_find_eq_wwfr": ("handover", "tape_measure"),
                "chorus_wwfr": ("handover",),
            },
            goals=(
                *(AtLeast("chorus", t, 0.7) for t in Q1_TASKS),
                Ahead("chorus", "diffusion", Q1_TASKS, 0.40),
                SameBudget("diffusion", "chorus", Q1_TASKS),
                Ahead(
                    "chorus",
                    "no_images",
                    Q1_TASKS,
                    0.20,
                    text="CHORUS ahead of CHORUS (w/o images) by ≥ 20 % "
                    "(mean over the q1 tasks): the cameras carry the coordination",
                ),
            ),
            ablations=ABLATIONS,
        ),
        Experiment(
            "q2",
            "Does weight sharing make a robot react better to its teammate (handover under perturbation)?",
            ("handover",),
            (
                "chorus",
                "wo_ws",
                "chorus_floor",
                "chorus_rn",
                "wo_ws_rn",
                "chorus_rn_eq",
                "chorus_eq",
                "chorus_bal",
                "chorus_find",
                "chorus_find_eq",
                "wo_ws_find",
                "chorus_find_eq_ww",
                "chorus_find_eq_wwf",
                "chorus_find_eq_wwfr",
                "wo_ws_find_wwfr",
                "chorus_wwfr",
            ),
            PERTURBATION,
            goals=(
                AtLeast(
                    "chorus",
                    "handover",
                    0.7,
                    ("perturb_left", "perturb_right"),
                    "CHORUS recovers the perturbed handover in ≥ 70 % of trials (the paper's 14/20 and more)",
                ),
                Ahead(
                    "chorus",
                    "wo_ws",
                    ("handover",),
                    0.0,
                    ("perturb_left", "perturb_right"),
                    "CHORUS recovers more often than CHORUS (w/o WS)",
                ),
            ),
            # the weight-sharing claim on reach-noise demonstrations, then with the Kinova's exposure matched
            # (on those and on the canonical ones)
            pairs=(
                ("chorus_rn", "wo_ws_rn"),
                ("chorus_rn_eq", "wo_ws_rn"),
                ("chorus_rn_eq", "chorus_rn"),
                ("chorus_eq", "wo_ws"),
                ("chorus_bal", "wo_ws"),
                ("chorus_eq", "chorus_bal"),
                ("chorus_find_eq", "chorus_eq"),
                ("chorus_find_eq", "chorus_find"),
                ("chorus_find_eq", "wo_ws_find"),
                ("chorus_find_eq_ww", "chorus_find_eq"),
                ("chorus_find_eq_wwf", "chorus_find_eq_ww"),
                ("chorus_find_eq_wwfr", "chorus_find_eq_wwf"),
                ("chorus_find_eq_wwfr", "wo_ws_find_wwfr"),
                ("chorus_wwfr", "chorus"),
            ),
        ),
        Experiment(
            "q3",
            "How does CHORUS compare with a centralized VLA conditioned on the whole team?",
            Q1_TASKS,
            ("chorus", "centralized_down", "centralized_up", "chorus_bal"),
            only={"centralized_up": ("handover",)},  # the paper compares both rate reconciliations there (App. C)
            goals=(Ahead("chorus", "centralized_down", ("handover",), 0.0, significant=False),),
            pairs=(("chorus_bal", "centralized_down"),),  # the balanced sampler trial against the same team
        ),
        Experiment(
            "async",
            "Does decentralized execution tolerate latency and desynchronisation better than a centralized policy?",
            ("basket_lift",),
            ("chorus", "centralized_down"),
            ASYNC_VARIANTS,
            goals=(
                Ahead(
                    "chorus",
                    "centralized_down",
                    ("basket_lift",),
                    0.0,
                    SWEEP,
                    significant=False,
                    text="CHORUS at least as good as the centralized baseline over the sweep (pooled: added "
                    "latency, jitter, a stalled link, a late start)",
                ),
                Smoother(
                    "chorus",
                    "basket_lift",
                    "both_500ms_rtc",
                    "both_500ms",
                    0.5,
                    "real-time chunking at least halves the chunk-boundary jump at +500 ms",
                ),
                HoldsUp(
                    "chorus",
                    "basket_lift",
                    "both_500ms_rtc",
                    "standard",
                    "with real-time chunking, success at +500 ms no lower than with none added (within "
                    "the interval's half-width)",
                ),
            ),
        ),
        Experiment(
            "q4",
            "Does the same recipe scale to a three-robot team?",
            ("three_robot_transport",),
            ("chorus", "chorus_sn", "chorus_find"),
            # the report pairs each trial with CHORUS
            goals=(AtLeast("chorus", "three_robot_transport", 0.6),),
        ),
    )
}
ALL = (*EXPERIMENTS, "table1")


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise ChorusError(f"unknown experiment '{name}'{did_you_mean(name, ALL)}; experiments: {', '.join(ALL)}")
    return EXPERIMENTS[name]


# ----------------------------------------------------------------------------------------------- keys
def digest(obj: Any) -> str:
    """A short stable hash of a JSON-able object (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def model_key(
    task: str,
    method: str,
    seed: int,
    *,
    demos: int,
    method_settings: dict[str, Any],
    min_spread: float | None = None,
    demonstrators: Demonstrators | None = None,
) -> dict[str, Any]:
    """Everything that determines a trained model (``min_spread``: the method's normalisation floor where
    it is not the task preset's; ``demonstrators``: how its demonstrations were collected, each value keyed
    only where it is used, so that every model cached without it keeps its key)."""
    from chorus.sim.tasks import get_task
    from chorus.training.presets import get_preset

    preset = get_preset(task).data
    key = {
        "task": task,
        "revision": get_task(task).revision,
        "demos": demos,
        "method": method,
        "method_settings": method_settings,
        "min_spread": preset.min_spread if min_spread is None else min_spread,
        "delta_groups": list(preset.delta_groups),
        "seed": seed,
        "train_version": TRAIN_VERSION,
    }
    if demonstrators is not None:
        key.update(demonstrators.key())
    return key


def cell_key(model: dict[str, Any], settings: EvalSettings) -> dict[str, Any]:
    """Everything that determines an evaluated cell: its models and how they were evaluated."""
    return {"model": model, "settings": settings_key(settings), "eval_version": EVAL_VERSION}
