"""The methods the paper compares, each as three things: how it trains, how a trained checkpoint is
served, and how the team is deployed against it.

- ``chorus``: one LoRA policy on the pretrained tiny base, trained on every robot's tuples (with the image
  read-out, ``Budget.look_weight``), one copy per robot at deployment (decentralized, shared weights).
- ``wo_ws`` (CHORUS w/o weight sharing, ``chorus.baselines.per_robot``): the same initialisation and
  recipe (read-out included), one LoRA policy per robot trained only on that robot's tuples; decentralized.
- ``centralized_down`` / ``centralized_up`` (``chorus.baselines.centralized``): one LoRA policy on the
  same base for the whole team, fed every robot's cameras and state, predicting the joint action at the
  slowest (downsample) or fastest (upsample) robot's rate (with the read-out onto every member's look
  target); one controller gathers all observations.
- ``no_images`` (CHORUS w/o images): CHORUS's recipe with every camera absent in training and serving
  (``data.blind``), the ablation that says how much of a score the cameras carry.
- ``chorus_floor`` (CHORUS, normalisation floor 0.01): CHORUS's recipe with every state and action dim
  whose spread in the demonstrations is below 0.01 (data units: 1 cm, 10 mrad) held constant instead of
  scaled to unit size (``DataConfig.min_spread``; the recipe's floor is 1e-4). A scripted operator commands
  one fixed wrist orientation, so the measured orientation and base odometry vary only by tracking jitter
  (a few mrad, under a mm), which the 1e-4 floor blows up to unit size and a policy can key on.
- ``chorus_rn`` / ``wo_ws_rn`` (reach noise): CHORUS's and w/o WS's recipes on demonstrations collected
  with DART-style reach noise (``chorus sim collect --reach-noise``, ``REACH_NOISE_TRIAL``): the operators'
  hands are sent off their paths while they reach and the datasets record their own commands, so the
  demonstrations show the way back from a reach error. They train exactly as the method they are named
  after (``trains_as``): with the harness's ``--reach-noise`` at the same value they share its models.
- ``chorus_rn_eq`` (reach noise, w/o WS's exposure): CHORUS's recipe on the same reach-noise demonstrations,
  given per robot what w/o WS gives each of its policies: every robot equally likely in a batch
  (``weighting="balanced"``) and the steps multiplied by the team's size (``steps_per="robot"``). Handover
  samples per tuple and the YAM records at twice the Kinova's rate, so CHORUS's 1200 steps give the Kinova
  a third of their batches; w/o WS's Kinova gets 1200 batches of its own. This trial tells the two apart.
- ``chorus_eq`` (w/o WS's exposure): the same exposure on the canonical demonstrations (no reach noise).
- ``chorus_bal`` (robots balanced): CHORUS's steps with ``chorus_eq``'s balanced weighting only (the
  Kinova gets half of 1200 batches where CHORUS gives it a third): the robot sampler's share at equal compute.
- ``chorus_sn`` (state noise): CHORUS's recipe with Gaussian noise on every training tuple's state
  (``DataConfig.state_noise``, ``STATE_NOISE_TRIAL`` in normalised units): a demonstrator holds a base or a
  pose still to the millimetre while it waits, so "this dim exactly as it was" can stand for the wait, and a
  policy whose own loop moves that dim by a bin leaves it (three_robot_transport's YAM-2, docs/experiments.md).
- ``chorus_find`` (finding base): CHORUS's recipe from ``FIND_BASE`` instead of the committed base, a
  ``pi05_tiny_stem`` pretrained so that its first plan goes toward the object its cameras show (reach slope
  0.34–0.56 on new scenes, the committed base's about 0): does a base that finds its object make a team
  that finds its own?
- ``chorus_find_eq`` (finding base, w/o WS's exposure): ``chorus_find`` with ``chorus_eq``'s exposure: the
  base whose YAM finds its object, and a Kinova given as many batches as w/o WS's (tape_measure, handover).
- ``wo_ws_find`` (w/o WS, finding base): w/o WS's recipe from ``FIND_BASE``, one policy per robot, the pair
  of ``chorus_find_eq`` (which gives each robot this exposure) that differs only in sharing the weights.
- ``chorus_find_eq_ww`` (wandering wrists): ``chorus_find_eq`` on demonstrations whose operators' wrists
  wander (``chorus sim collect --wrist-wander``, ``WRIST_WANDER_TRIAL``): a scripted operator holds its wrist
  at one orientation to the microradian through a grasp and hold, and the handover Kinova's policy opens its
  gripper when its own wrist is a few mrad off (``chorus eval gripper``: 25 of 27 openings).
- ``chorus_find_eq_wwf`` (wandering wrists, floor 0.01): ``chorus_find_eq_ww`` with ``chorus_floor``'s
  normalisation floor: with the wrist no longer marking the hold, the handover YAM's policy lets go on its
  base odometry, which only jitters (25 of 26 openings); under the floor those dims stay constant.
- ``chorus_find_eq_wwfr`` (retries): ``chorus_find_eq_wwf`` on demonstrations in which the handover
  Kinova's first grasp closes on air in ``RETRY_SHARE_TRIAL`` of the episodes, is felt and tried again
  (``chorus sim collect --retry-share``): with the wrist no longer opening it, a Kinova's close on air was
  final (98 of 103 closed queries shut on nothing), and nothing it was shown ever retried.
- ``wo_ws_find_wwfr`` (w/o WS on them): ``wo_ws_find``'s recipe (one policy per robot from the finding
  base) with the floor on ``chorus_find_eq_wwfr``'s demonstrations: that trial's pair differing only in
  sharing the weights (Q2).
- ``chorus_wwfr`` (the canonical recipe on them): CHORUS's recipe (its base, sampler and 1200 steps) with
  the 0.01 floor on the same wandering-wrist, retrying demonstrations: what those demonstrators would give
  the canonical cells if they became handover's next revision.
- ``diffusion`` (``chorus.baselines.diffusion``): one diffusion policy per robot from scratch, on that
  robot's own cameras, state history (2 frames) and actions; decentralized.

A trained method is ``{robot: checkpoint}`` (the same checkpoint for every robot under weight sharing,
``team`` for the centralized one). The evaluation runner serves it with the method's ``load`` and runs
its ``deployment``; it never names a method.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from chorus.errors import ChorusError, did_you_mean
from chorus.runtime.deployment import DECENTRALIZED, Deployment
from chorus.serving.protocol import ServedPolicy
from chorus.sim.demonstrators import Demonstrators


@dataclass(frozen=True)
class Budget:
    """How much each trained model gets (the CPU-sized defaults; the paper's recipe is the pi05 presets)."""

    steps: int = 1200  # LoRA finetuning steps per policy
    base: str = "assets/pi05_tiny_base"
    #: from-scratch diffusion-policy steps per team, split evenly over its robots (trained one after
    #: another): a team's diffusion policies then train for about the wall clock of one CHORUS policy
    #: (q1's goal table checks it on every seed; docs/experiments.md has the per-step costs)
    diffusion_steps: int = 1500
    #: the image read-out's weight (``TrainConfig.look_weight``) for the methods that look through the tiny
    #: VLA's cameras (CHORUS, w/o WS, the centralized ones); chosen on tuning scenes (docs/experiments.md)
    look_weight: float = 0.1


#: the normalisation floor ``chorus_floor`` trains with (data units), chosen on handover's tuning scenes
#: (docs/experiments.md): above the jitter of a commanded-constant dim, below any motion a task makes
FLOOR_TRIAL = 0.01
#: the reach noise (m, std per axis) ``chorus_rn`` and ``wo_ws_rn`` collect their demonstrations with,
#: chosen on handover's tuning scenes (docs/experiments.md): a third of the Kinova's first-close error there
REACH_NOISE_TRIAL = 0.015
#: the state noise ``chorus_sn`` trains with (std, normalised units: about 6 of the prompt's 256 state bins),
#: the value measured on handover before (docs/training.md)
STATE_NOISE_TRIAL = 0.05
#: the base ``chorus_find`` finetunes: pretrained (from the stem) where no word of an instruction can stand for
#: where its object is, on nearly only first frames, so that its first plan goes toward the object it sees
#: (assets/pi05_tiny_find_base/README.md; chosen on reach probes of new pretraining scenes, docs/experiments.md)
FIND_BASE = "assets/pi05_tiny_find_base"
#: rad, the largest angle per axis ``chorus_find_eq_ww``'s demonstrators' wrists wander by (a person's: 0.01-0.03)
WRIST_WANDER_TRIAL = 0.02
#: the share of demonstrations whose first grasp misses and is tried again in the retry trial (``chorus sim
#: collect --retry-share``): about the share of closes on air a trial's Kinova made (docs/experiments.md)
RETRY_SHARE_TRIAL = 0.4

Trainer = Callable[[str, Path, Path, int, Budget], dict[str, str]]  # (task, data, out, seed, budget)
Loader = Callable[..., ServedPolicy]  # (checkpoint, *, device, noise_scale) -> a served policy


def load_policy(path: str | Path, *, device: str = "cpu", noise_scale: float | None = None) -> ServedPolicy:
    from chorus.policy import DEFAULT_NOISE_SCALE, Policy

    return Policy.load(path, device=device, noise_scale=DEFAULT_NOISE_SCALE if noise_scale is None else noise_scale)


def load_diffusion_policy(path: str | Path, *, device: str = "cpu", noise_scale: float | None = None) -> ServedPolicy:
    from chorus.baselines.diffusion.policy import DiffusionRobots
    from chorus.policy import DEFAULT_NOISE_SCALE

    return DiffusionRobots.load(
        path, device=device, noise_scale=DEFAULT_NOISE_SCALE if noise_scale is None else noise_scale
    )


@dataclass(frozen=True)
class Method:
    name: str
    label: str  # as in the paper's figures
    train: Trainer
    load: Loader = load_policy
    deployment: Deployment = DECENTRALIZED
    steps: Callable[[Budget], int] = lambda b: b.steps  # training steps of this method's budget
    #: what the steps count: each policy's, a team's (split over its robots), or each robot's share of one
    #: shared policy's (which then trains the steps times the team's size, every robot equally likely)
    steps_per: Literal["policy", "team", "robot"] = "policy"
    looks: bool = False  # trains with the image read-out (Budget.look_weight)
    #: the normalisation floor this method trains with, where it is not the task preset's
    #: (``DataConfig.min_spread``; part of its models' key through ``chorus.eval.protocol.model_key``)
    min_spread: float | None = None
    #: how this method's demonstrations are collected (``chorus sim collect``'s): reach noise 0 takes the
    #: harness's setting; wandering wrists and retries none, the protocol's
    demonstrators: Demonstrators = dataclasses.field(default_factory=Demonstrators)
    #: the method whose recipe it trains with, where it is another's on other data (its models' key names it)
    trains_as: str | None = None
    #: the robot sampler's weighting, where it is not the task preset's (``DataConfig.weighting``)
    weighting: str | None = None
    #: std of the noise on each training tuple's state, normalised units (``DataConfig.state_noise``; 0: none)
    state_noise: float = 0.0
    #: the pretrained base it finetunes, where it is not the budget's (a trial of another base: the harness's
    #: ``--base`` does not replace it)
    base: str | None = None

    @property
    def recipe(self) -> str:
        """The name its models are keyed by: its own, or the method it trains as."""
        return self.trains_as or self.name

    def look_weight(self, budget: Budget) -> float:
        return budget.look_weight if self.looks else 0.0

    def budget(self, budget: Budget) -> Budget:
        """What this method trains with: the budget, with its own base and its read-out weight."""
        return dataclasses.replace(budget, base=self.base or budget.base, look_weight=self.look_weight(budget))

    def settings(self, budget: Budget) -> dict:
        """What of the budget determines this method's models (part of their cache key; the read-out's
        weight only where it is used, so models trained before it existed keep their keys). The base is
        keyed by its path, and by its weights where they are not the committed base's: a base pretrained
        again in place never reuses the models of the old one."""
        base = self.budget(budget).base if self.recipe != "diffusion" else None
        out: dict = {"steps": self.steps(budget), "base": base}
        if self.steps_per != "policy":
            out["steps_per"] = self.steps_per
        weights = None if base is None else weights_digest(base)
        if weights is not None and weights != TINY_BASE_WEIGHTS:
            out["base_weights"] = weights
        if self.look_weight(budget) > 0:
            out["look_weight"] = self.look_weight(budget)
        if self.weighting is not None:
            out["weighting"] = self.weighting
        if self.state_noise > 0:  # keyed only where used: every model cached before it keeps its key
            out["state_noise"] = self.state_noise
        return out


#: the weights (``model/model.safetensors``, sha256, 16 hex) of the tiny base every model cached before
#: weights were keyed was trained from; never to be changed: another base's models key apart by theirs
TINY_BASE_WEIGHTS = "9a32ce2514f5cad7"


@functools.lru_cache(maxsize=16)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def weights_digest(base: str | Path) -> str | None:
    """sha256 (16 hex) of a checkpoint's ``model/model.safetensors``; None where there is none."""
    f = Path(base) / "model" / "model.safetensors"
    if not f.is_file():
        return None
    st = f.stat()
    return _file_digest(str(f.resolve()), st.st_size, st.st_mtime_ns)


def _train_shared(
    *,
    blind: bool,
    min_spread: float | None = None,
    weighting: str | None = None,
    steps_per_robot: bool = False,
    state_noise: float = 0.0,
) -> Trainer:
    """One policy on every robot's tuples (``weighting``: the sampler's, instead of the preset's;
    ``steps_per_robot``: the budget's steps count each robot's share, so the policy trains them times the
    team's size; ``state_noise``: the training states' noise, normalised units)."""

    def trainer(task: str, data: Path, out: Path, seed: int, budget: Budget) -> dict[str, str]:
        import dataclasses

        from chorus.data.team import TeamDataset
        from chorus.training.presets import shortened_finetune
        from chorus.training.trainer import train_to_completion

        robots = TeamDataset(data, check_videos=False).robot_names
        steps = budget.steps * len(robots) if steps_per_robot else budget.steps
        cfg = shortened_finetune(task, data=data, runs_dir=out, exp_name="team", steps=steps,
                                 init=budget.base, seed=seed)  # fmt: skip
        if weighting is not None:  # instead of the preset's per-robot weights, not on top of them
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, weighting=weighting, robot_weights={}))
        if blind:  # no cameras, so nothing to read out
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, blind=True, augment_shift=0))
        else:
            cfg = dataclasses.replace(cfg, look_weight=budget.look_weight)
        if min_spread is not None:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, min_spread=min_spread))
        if state_noise > 0:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, state_noise=state_noise))
        run = train_to_completion(cfg)
        return dict.fromkeys(robots, str(run))

    return trainer


train_chorus = _train_shared(blind=False)


def train_wo_ws(
    task: str, data: Path, out: Path, seed: int, budget: Budget, *, min_spread: float | None = None
) -> dict[str, str]:
    """``min_spread``: the normalisation floor, where it is not the preset's (a method's ``min_spread``)."""
    from chorus.baselines.per_robot import train_per_robot

    return train_per_robot(task, data, out, steps=budget.steps, init=budget.base, seed=seed,
                           look_weight=budget.look_weight, min_spread=min_spread)  # fmt: skip


def _train_centralized(rate: str) -> Trainer:
    def trainer(task: str, data: Path, out: Path, seed: int, budget: Budget) -> dict[str, str]:
        from chorus.baselines.centralized import TEAM_ROBOT, train_centralized

        run = train_centralized(task, data, out, rate=rate, steps=budget.steps, init=budget.base, seed=seed,  # type: ignore[arg-type]
                                look_weight=budget.look_weight)  # fmt: skip
        return {TEAM_ROBOT: str(run)}

    return trainer


def train_diffusion_baseline(task: str, data: Path, out: Path, seed: int, budget: Budget) -> dict[str, str]:
    from chorus.baselines.diffusion.train import DiffusionTrainConfig, chunk_horizon, finished_with, train_diffusion
    from chorus.data.team import TeamDataset
    from chorus.sim.tasks import get_task
    from chorus.training.presets import get_preset

    execution_s = get_task(task).execution_s
    floor = get_preset(task).data.min_spread  # the same normalisation floor as the task's VLA policies
    out_ckpts = {}
    robots = TeamDataset(data, check_videos=False).robots
    for r in robots:
        cfg = DiffusionTrainConfig(
            steps=max(1, budget.diffusion_steps // len(robots)),
            horizon=chunk_horizon(r.spec.control_hz, execution_s),
            seed=seed,
            min_spread=floor,
        )
        done = finished_with(out / r.name, data, cfg)  # a robot trained before an interruption is not retrained
        out_ckpts[r.name] = str(out / r.name if done else train_diffusion(data, r.name, out / r.name, cfg))
    return out_ckpts


def _shared_trial(
    name: str,
    label: str,
    *,
    min_spread: float | None = None,
    weighting: str | None = None,
    steps_per: Literal["policy", "robot"] = "policy",
    demonstrators: Demonstrators | None = None,
    state_noise: float = 0.0,
    base: str | None = None,
) -> Method:
    """CHORUS's recipe (read-out included) with one change, stated once: the same values make its models'
    key (``Method.settings``) and the training it runs, so the two cannot drift apart."""
    train = _train_shared(blind=False, min_spread=min_spread, weighting=weighting,
                          steps_per_robot=steps_per == "robot", state_noise=state_noise)  # fmt: skip
    return Method(name, label, train, looks=True, min_spread=min_spread, demonstrators=demonstrators or Demonstrators(),
                  steps_per=steps_per, weighting=weighting, state_noise=state_noise, base=base)  # fmt: skip


def _find_eq_trial(name: str, label: str, **change: Any) -> Method:
    """``chorus_find_eq`` (the finding base, w/o WS's exposure) with ``change`` on top (``_shared_trial``'s)."""
    return _shared_trial(name, label, base=FIND_BASE, weighting="balanced", steps_per="robot", **change)


def _wo_ws_trial(name: str, label: str, *, min_spread: float, base: str, demonstrators: Demonstrators) -> Method:
    """w/o WS's recipe with one change of floor, base and data, each stated once for its key and training."""
    train = functools.partial(train_wo_ws, min_spread=min_spread)
    return Method(name, label, train, looks=True, base=base, min_spread=min_spread, demonstrators=demonstrators)


#: the demonstrations of the wandering-wrist trials, and of the retry trials
WANDER = Demonstrators(wrist_wander=WRIST_WANDER_TRIAL)
WANDER_RETRY = Demonstrators(wrist_wander=WRIST_WANDER_TRIAL, retry_share=RETRY_SHARE_TRIAL)


def _centralized_deployment() -> Deployment:
    from chorus.baselines.centralized.deploy import CENTRALIZED

    return CENTRALIZED


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("chorus", "CHORUS", train_chorus, looks=True),
        Method("wo_ws", "CHORUS (w/o WS)", train_wo_ws, looks=True),
        # the same recipe with every camera absent in training and serving: what the state and prompt alone give
        Method("no_images", "CHORUS (w/o images)", _train_shared(blind=True)),
        # the same recipe with the state's tracking jitter held constant instead of scaled to unit size
        _shared_trial("chorus_floor", "CHORUS (floor 0.01)", min_spread=FLOOR_TRIAL),
        # the same recipes on demonstrations with reach noise: do they show the way back from a reach error?
        Method(
            "chorus_rn",
            "CHORUS (reach noise)",
            train_chorus,
            looks=True,
            demonstrators=Demonstrators(reach_noise=REACH_NOISE_TRIAL),
            trains_as="chorus",
        ),
        Method(
            "wo_ws_rn",
            "CHORUS (w/o WS, reach noise)",
            train_wo_ws,
            looks=True,
            demonstrators=Demonstrators(reach_noise=REACH_NOISE_TRIAL),
            trains_as="wo_ws",
        ),
        # CHORUS on them with the exposure per robot that w/o WS gives: is the gap weight sharing or batches?
        _shared_trial(
            "chorus_rn_eq",
            "CHORUS (reach noise, w/o WS's exposure)",
            demonstrators=Demonstrators(reach_noise=REACH_NOISE_TRIAL),
            weighting="balanced",
            steps_per="robot",
        ),
        # the same question on the canonical demonstrations, where w/o WS's Kinova waits for the book it sees
        _shared_trial("chorus_eq", "CHORUS (w/o WS's exposure)", weighting="balanced", steps_per="robot"),
        # ... and with only the weighting of it, at CHORUS's own steps: does the sampler alone give it back?
        _shared_trial("chorus_bal", "CHORUS (robots balanced)", weighting="balanced"),
        # noise on the training states: may a policy still tell a wait from one bin of its own state?
        _shared_trial("chorus_sn", "CHORUS (state noise)", state_noise=STATE_NOISE_TRIAL),
        # the same recipe from a base whose first plan goes toward its object: does finding it help a team?
        _shared_trial("chorus_find", "CHORUS (finding base)", base=FIND_BASE),
        # ... and with w/o WS's exposure: the base's YAM and the exposure's Kinova in one recipe
        _find_eq_trial("chorus_find_eq", "CHORUS (finding base, w/o WS's exposure)"),
        # ... and its pair without weight sharing: the Q2 question on the finding base
        Method("wo_ws_find", "CHORUS (w/o WS, finding base)", train_wo_ws, looks=True, base=FIND_BASE),
        # chorus_find_eq on demonstrations whose wrists wander: may the wrist still mark the hold?
        _find_eq_trial(
            "chorus_find_eq_ww", "CHORUS (finding base, w/o WS's exposure, wandering wrists)", demonstrators=WANDER
        ),
        # ... and with the floor of chorus_floor, under which the base dims that only jitter stay constant
        _find_eq_trial(
            "chorus_find_eq_wwf",
            "CHORUS (finding base, w/o WS's exposure, wandering wrists, floor 0.01)",
            demonstrators=WANDER,
            min_spread=FLOOR_TRIAL,
        ),
        # ... on demonstrations whose Kinova sometimes closes on air and grasps again: a close on air is final
        _find_eq_trial(
            "chorus_find_eq_wwfr",
            "CHORUS (finding base, w/o WS's exposure, wandering wrists, floor 0.01, retries)",
            demonstrators=WANDER_RETRY,
            min_spread=FLOOR_TRIAL,
        ),
        # ... and its pair without weight sharing, one policy per robot on the same data, base and floor: the
        # Q2 question where the shared policy recovers most
        _wo_ws_trial(
            "wo_ws_find_wwfr",
            "CHORUS (w/o WS, finding base, wandering wrists, floor 0.01, retries)",
            min_spread=FLOOR_TRIAL,
            base=FIND_BASE,
            demonstrators=WANDER_RETRY,
        ),
        # CHORUS's own recipe (committed base, its sampler and steps) on those demonstrations with the floor:
        # would they, adopted as handover's next revision, move the canonical cells?
        _shared_trial(
            "chorus_wwfr",
            "CHORUS (wandering wrists, floor 0.01, retries)",
            demonstrators=WANDER_RETRY,
            min_spread=FLOOR_TRIAL,
        ),
        Method(
            "centralized_down",
            "VLA Centralized (downsample)",
            _train_centralized("downsample"),
            deployment=_centralized_deployment(),
            looks=True,  # onto every member's look target, from every camera
        ),
        Method(
            "centralized_up",
            "VLA Centralized (upsample)",
            _train_centralized("upsample"),
            deployment=_centralized_deployment(),
            looks=True,  # onto every member's look target, from every camera
        ),
        Method(
            "diffusion",
            "Diffusion Policy",
            train_diffusion_baseline,
            load=load_diffusion_policy,
            steps=lambda b: b.diffusion_steps,
            steps_per="team",
        ),
    )
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ChorusError(f"unknown method '{name}'{did_you_mean(name, METHODS)}; methods: {', '.join(METHODS)}")
    return METHODS[name]


def method_of_checkpoint(path: str | Path) -> Method:
    """The method a checkpoint was trained by, read from it: a diffusion policy, a centralized policy
    (one robot named ``team``), or a CHORUS-style team policy (CHORUS, or one robot's w/o WS policy)."""
    from chorus.baselines.centralized import TEAM_ROBOT
    from chorus.baselines.diffusion.train import is_diffusion_checkpoint
    from chorus.checkpoint import read_meta, resolve_checkpoint

    if is_diffusion_checkpoint(path):
        return METHODS["diffusion"]
    meta, _ = read_meta(resolve_checkpoint(path))
    if [r.name for r in meta.robots] == [TEAM_ROBOT]:
        return METHODS["centralized_down"]  # (downsample and upsample deploy alike)
    return METHODS["chorus"]
