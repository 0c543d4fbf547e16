"""The policy: a trained checkpoint + the robots' transform pipelines -> actions in each robot's own layout.

``Policy.infer(robot, obs)`` is the one call that the server, the simulated rollouts and a real robot
share. Observations are checked against the robot's embodiment before anything touches the model;
several robots' queries go through one forward pass with ``infer_batch``.

>>> # policy = Policy.load("runs/basket_lift/a")
>>> # policy.infer("kinova", {"images": {"top": img, "wrist": img2}, "state": state})  # (H, 8) float32
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from chorus.checkpoint import RobotCard, load_policy_model, read_meta
from chorus.data.team import team_prompt
from chorus.embodiments import EmbodimentSpec
from chorus.errors import ChorusError
from chorus.models.inputs import inputs_for_checkpoint
from chorus.models.pi05.guidance import MAX_GUIDANCE, Inpainting, soft_mask
from chorus.transforms import RobotPipeline


class ObservationError(ChorusError):
    """An observation that does not fit the robot it claims to come from."""


def shown(value: Any, limit: int = 60) -> str:
    """A client's value as it may appear in an error: its repr, cut to ``limit`` characters, so an error
    (and the log line behind it) never grows with what the client sent."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


#: The sampling noise scale the CLI, the evaluations and the server default to: 0 returns each observation's
#: deterministic chunk (π0.5's standard sampling is 1). Chosen on the evidence in docs/experiments.md.
DEFAULT_NOISE_SCALE = 0.0

#: What a query may hold: the robot's name, its own cameras and state, and optionally a task instruction,
#: as ``prompt`` (openpi's clients) or ``task``. Any other key is an error.
#: ``prev_actions`` and ``delay`` are optional, for real-time chunking (``check_stitch``); openpi's clients omit them.
OBSERVATION_KEYS = frozenset({"robot", "images", "state", "task", "prompt", "prev_actions", "delay"})
MAX_INSTRUCTION_CHARS = 500


@dataclass(frozen=True)
class Query:
    robot: str
    obs: Mapping[str, Any]


def check_observation(robot: str, spec: EmbodimentSpec, obs: Mapping[str, Any], *, history: int | None = None) -> None:
    """Raise ObservationError unless ``obs`` is one observation of ``robot`` (embodiment ``spec``): its cameras
    as uint8 (H, W, 3) at their recorded size, its state as finite (state_dim,) numbers. ``history`` n:
    the last n observations stacked on a leading axis, oldest first ((n, H, W, 3) and (n, state_dim))."""
    if not isinstance(obs, Mapping):
        raise ObservationError("an observation is a map with 'images' and 'state'")
    extra = set(obs) - OBSERVATION_KEYS
    if extra:
        keys = shown(sorted(map(str, extra))[:8], 200)
        raise ObservationError(f"unexpected keys {keys} (a query holds {sorted(OBSERVATION_KEYS)})")
    images, state = obs.get("images"), obs.get("state")
    if not isinstance(images, Mapping):
        raise ObservationError("'images' must map camera names to arrays")
    lead = () if history is None else (history,)
    want = {c.name: (*lead, c.height, c.width, 3) for c in spec.cameras}
    if set(images) != set(want):
        raise ObservationError(f"{robot} sends cameras {sorted(want)}, got {shown(sorted(map(str, images)), 200)}")
    for cam, shape in want.items():
        img = images[cam]
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != shape:
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ObservationError(f"camera '{cam}' must be uint8 {shape}, got {got}")
    s_shape = (*lead, spec.state_dim)
    if not isinstance(state, np.ndarray) or state.dtype.kind not in "fiu" or state.shape != s_shape:
        got = f"{state.dtype} {state.shape}" if isinstance(state, np.ndarray) else type(state).__name__
        raise ObservationError(f"'state' must be numeric {s_shape}, got {got}")
    if not np.isfinite(state).all():
        raise ObservationError("'state' holds NaN or inf")
    instruction(obs)  # 'task' / 'prompt' well formed


def check_stitch(spec: EmbodimentSpec, obs: Mapping[str, Any], horizon: int | None) -> tuple[np.ndarray, int] | None:
    """A query's real-time chunking request, checked: ``prev_actions`` (L, action_dim), what the robot's
    running chunk commands from this observation's tick on, in its own units, 1 <= L <= ``horizon``; and
    ``delay`` d, 0 <= d <= L, the ticks it will execute before the answer can start. Both or neither."""
    has = [k in obs for k in ("prev_actions", "delay")]
    if not any(has):
        return None
    if not all(has):
        raise ObservationError("real-time chunking sends both 'prev_actions' and 'delay'")
    prev, delay = obs["prev_actions"], obs["delay"]
    if (
        not isinstance(prev, np.ndarray)
        or prev.dtype.kind not in "fiu"
        or prev.ndim != 2
        or prev.shape[1] != spec.action_dim
    ):
        got = f"{prev.dtype} {prev.shape}" if isinstance(prev, np.ndarray) else type(prev).__name__
        raise ObservationError(f"'prev_actions' must be numeric (L, {spec.action_dim}), got {got}")
    top = len(prev) if horizon is None else horizon
    if not 1 <= len(prev) <= top:
        raise ObservationError(f"'prev_actions' holds {len(prev)} actions; send 1 to {top} (the horizon)")
    if not np.isfinite(prev).all():
        raise ObservationError("'prev_actions' holds NaN or inf")
    if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or not 0 <= delay <= len(prev):
        raise ObservationError(f"'delay' must be an integer number of ticks in [0, {len(prev)}], got {shown(delay)}")
    return prev.astype(np.float64), int(delay)


def instruction(obs: Mapping[str, Any]) -> str | None:
    """The query's task instruction, if it sends one: ``prompt`` (openpi's clients send it with every
    observation) or ``task``, a string of at most MAX_INSTRUCTION_CHARS characters; both only if equal."""
    given = {k: obs[k] for k in ("prompt", "task") if obs.get(k) is not None}
    for key, text in given.items():
        if not isinstance(text, str) or len(text) > MAX_INSTRUCTION_CHARS:
            raise ObservationError(f"'{key}' must be a string of at most {MAX_INSTRUCTION_CHARS} characters")
    if len(set(given.values())) > 1:
        raise ObservationError("'prompt' and 'task' differ; send one instruction")
    text = next(iter(given.values()), "").strip()
    return text or None


def check_noise_scale(noise_scale: float) -> float:
    """The sampling noise scale as a float, or ChorusError: a finite number >= 0 (1 = π0.5's sampling)."""
    x = float(noise_scale)
    if not np.isfinite(x) or x < 0:
        raise ChorusError(f"the noise scale must be a finite number >= 0 (1: standard sampling), got {noise_scale}")
    return x


def check_max_guidance(max_guidance: float) -> float:
    """Real-time chunking's maximum guidance weight as a float, or ChorusError: a finite number >= 0."""
    x = float(max_guidance)
    if not (np.isfinite(x) and x >= 0):
        raise ChorusError(f"--max-guidance (the maximum guidance weight) must be finite and >= 0, got {max_guidance}")
    return x


def robot_metadata(card: RobotCard, horizon: int, n_obs_steps: int = 1) -> dict[str, Any]:
    """One robot's entry of a server's metadata: rate, action layout (which dims are grippers) and limits,
    cameras, prompt, horizon, and how many consecutive observations each query carries (``n_obs_steps``)."""
    s = card.spec
    return {
        "embodiment": s.key,
        "control_hz": float(s.control_hz),
        "action_dim": s.action_dim,
        "state_dim": s.state_dim,
        "action_names": s.action_names,
        "gripper_dims": [int(i) for i in np.flatnonzero(s.gripper_action_mask)],
        "action_low": s.action_low.astype(np.float32),
        "action_high": s.action_high.astype(np.float32),
        "cameras": {c.name: [c.height, c.width] for c in s.cameras},
        "prompt": card.prompt,
        "horizon": horizon,
        "n_obs_steps": n_obs_steps,
    }


class Policy:
    """``noise_scale`` multiplies the flow's starting noise: 1 samples as π0.5 does, 0 (the default,
    :data:`DEFAULT_NOISE_SCALE`) returns each observation's deterministic chunk (docs/serving.md)."""

    def __init__(
        self,
        model: torch.nn.Module,
        ckpt: Path,
        *,
        device: str = "cpu",
        num_steps: int | None = None,
        noise_scale: float = DEFAULT_NOISE_SCALE,
        max_guidance: float = MAX_GUIDANCE,
    ) -> None:
        self.model, self.checkpoint, self.device = model.to(device), ckpt, device
        self.meta, self.stats = read_meta(ckpt)
        self.inputs = inputs_for_checkpoint(ckpt, model.config)
        self.robots: dict[str, RobotCard] = {r.name: r for r in self.meta.robots}
        self.pipelines = {
            r.name: RobotPipeline(
                r.spec,
                self.stats[r.name],
                slots=self.meta.slots,
                image_hw=self.meta.image_hw,
                norm_mode=self.meta.norm_mode,
                delta_groups=self.meta.delta_groups,
                min_spread=self.meta.min_spread,
                blind=self.meta.blind,
            )
            for r in self.meta.robots
        }
        self.num_steps = num_steps
        self.noise_scale = check_noise_scale(noise_scale)
        #: real-time chunking's maximum guidance weight β (0: the frozen prefix only, no guidance)
        self.max_guidance = check_max_guidance(max_guidance)

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        device: str = "cpu",
        use_ema: bool = True,
        num_steps: int | None = None,
        noise_scale: float = DEFAULT_NOISE_SCALE,
        max_guidance: float = MAX_GUIDANCE,
    ) -> Policy:
        check_noise_scale(noise_scale)  # before the weights load
        model, ckpt = load_policy_model(path, device=device, use_ema=use_ema)
        return cls(model, ckpt, device=device, num_steps=num_steps, noise_scale=noise_scale, max_guidance=max_guidance)

    @property
    def horizon(self) -> int:
        return self.model.config.action_horizon

    def metadata(self) -> dict[str, Any]:
        """What a client needs to know: per robot its rate, action layout and limits, cameras, horizon."""
        out = {name: robot_metadata(r, self.horizon) for name, r in self.robots.items()}
        return {
            "robots": out,
            "team": self.meta.team,
            "source": self.meta.source,
            "horizon": self.horizon,
            "noise_scale": self.noise_scale,
            "stitching": {
                "keys": ["prev_actions", "delay"],
                "max_guidance": self.max_guidance,
                "note": "optional real-time chunking: the running chunk from this tick on (L, action_dim) in the "
                "robot's units and the ticks d it executes before the answer starts; the answer's first d "
                "actions are those",
            },
            "instruction": {
                "keys": ["prompt", "task"],
                "max_chars": MAX_INSTRUCTION_CHARS,
                "max_tokens": self.model.config.max_token_len,
                "format": "<identity> <role> Task: <prompt>",
                "note": "optional; replaces the task text only, the robot's identity and role stay the checkpoint's",
            },
        }

    # ------------------------------------------------------------------------------------- validation
    def check(self, robot: str, obs: Mapping[str, Any]) -> None:
        """Raise ObservationError unless ``obs`` is exactly what ``robot`` sends: its cameras as uint8
        (H, W, 3) at their recorded size, its state as finite (state_dim,) numbers."""
        if robot not in self.robots:
            raise ObservationError(f"unknown robot {shown(robot)}; this policy serves {sorted(self.robots)}")
        check_observation(robot, self.robots[robot].spec, obs)
        check_stitch(self.robots[robot].spec, obs, self.horizon)
        text = instruction(obs)
        if self.meta.source == "corpus" and text is None:
            raise ObservationError("this policy was trained on single-robot tasks: send the 'task' (or 'prompt') text")
        if text is not None:
            self._check_prompt_fits(robot, text)

    @functools.lru_cache(maxsize=256)  # noqa: B019 (bounded; a policy lives as long as its server)
    def _check_prompt_fits(self, robot: str, text: str) -> None:
        card = self.robots[robot]
        need = self.inputs.prompt_length(team_prompt(card.identity, text), card.spec.state_dim)
        limit = self.model.config.max_token_len
        if need > limit:
            raise ObservationError(
                f"the prompt needs up to {need} tokens with {robot}'s identity and state, the model takes {limit}; "
                "send a shorter task instruction"
            )

    # -------------------------------------------------------------------------------------- inference
    def prepare(self, q: Query) -> dict[str, Any]:
        """One query as the model's input item: the robot's transformed state and images, and its prompt."""
        card, pipe = self.robots[q.robot], self.pipelines[q.robot]
        out = pipe.inputs({"state": np.asarray(q.obs["state"], np.float64), "images": dict(q.obs["images"])})
        task = instruction(q.obs) or card.task
        return {
            "prompt": team_prompt(card.identity, task),
            "state": torch.from_numpy(out["state"]),
            "state_dim_mask": torch.from_numpy(out["state_dim_mask"]),
            "images": {s: torch.from_numpy(v) for s, v in out["images"].items()},
            "image_masks": {s: torch.tensor(v) for s, v in out["image_masks"].items()},
            **self._stitch_target(q, out["action_dim_mask"]),
        }

    def _stitch_target(self, q: Query, dim_mask: np.ndarray) -> dict[str, torch.Tensor]:
        """The running chunk as the model's normalised, padded target (H, 32), its soft mask (H, 32) and
        delay; zeros (no guidance) for a query without one."""
        h, width = self.horizon, len(dim_mask)
        target, weights, delay = np.zeros((h, width), np.float32), torch.zeros(h, width), 0
        req = check_stitch(self.robots[q.robot].spec, q.obs, h)
        if req is not None:
            prev, delay = req
            state = np.asarray(q.obs["state"], np.float64)
            t = self.pipelines[q.robot].action_inputs(prev, state)  # (L, 32)
            target[: len(t)] = t
            weights = soft_mask(delay, len(t), h)[:, None] * torch.from_numpy(dim_mask.astype(np.float32))
        return {
            "stitch_target": torch.from_numpy(target),
            "stitch_weights": weights,
            "stitch_delay": torch.tensor(delay),
        }

    @torch.no_grad()
    def infer_batch(
        self, queries: Sequence[Query], *, noise: torch.Tensor | None = None, checked: bool = False
    ) -> list[np.ndarray]:
        """One forward pass for every query (any mix of robots) -> per query (H, action_dim) float32 in the
        robot's own units, clipped to its limits. ``checked``: the caller already ran :meth:`check`."""
        if not checked:
            for q in queries:
                self.check(q.robot, q.obs)
        actions = self.sample([self.prepare(q) for q in queries], noise=noise)
        return [
            self.pipelines[q.robot].outputs(a, np.asarray(q.obs["state"], np.float64))
            for q, a in zip(queries, actions, strict=True)
        ]

    @torch.no_grad()
    def sample(self, items: Sequence[Mapping[str, Any]], *, noise: torch.Tensor | None = None) -> np.ndarray:
        """Prepared items (:meth:`prepare`) -> (B, H, action_dim) float32 chunks, still normalised and padded."""
        batch = default_collate(list(items))
        obs = self.inputs.observation(batch).to(self.device)
        inpaint = None
        if "stitch_weights" in batch and (batch["stitch_weights"].any() or batch["stitch_delay"].any()):
            inpaint = Inpainting(batch["stitch_target"].to(self.device), batch["stitch_weights"].to(self.device),
                                 batch["stitch_delay"].to(self.device), max_guidance=self.max_guidance)  # fmt: skip
        out = self.model.sample_actions(
            obs, noise=noise, num_steps=self.num_steps, noise_scale=self.noise_scale, inpaint=inpaint
        )
        return out.float().cpu().numpy()

    def infer(self, robot: str, obs: Mapping[str, Any], *, noise: torch.Tensor | None = None) -> np.ndarray:
        return self.infer_batch([Query(robot, obs)], noise=noise)[0]
