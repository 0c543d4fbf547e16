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
OBSERVATION_KEYS = frozenset({"robot", "images", "state", "task", "prompt"})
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

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        device: str = "cpu",
        use_ema: bool = True,
        num_steps: int | None = None,
        noise_scale: float = DEFAULT_NOISE_SCALE,
    ) -> Policy:
        check_noise_scale(noise_scale)  # before the weights load
        model, ckpt = load_policy_model(path, device=device, use_ema=use_ema)
        return cls(model, ckpt, device=device, num_steps=num_steps, noise_scale=noise_scale)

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
        obs = self.inputs.observation(default_collate(list(items))).to(self.device)
        out = self.model.sample_actions(obs, noise=noise, num_steps=self.num_steps, noise_scale=self.noise_scale)
        return out.float().cpu().numpy()

    def infer(self, robot: str, obs: Mapping[str, Any], *, noise: torch.Tensor | None = None) -> np.ndarray:
        return self.infer_batch([Query(robot, obs)], noise=noise)[0]
