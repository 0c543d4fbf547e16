"""Real-time chunking: the soft mask, guided inpainting in the sampler (frozen prefix exact, weight 0 is
the plain sampler, a mixed batch equals its queries one at a time, guidance pulls towards the target),
the executor's query, and the policy and server in robot units."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from chorus_client import ChunkExecutor, PolicyClient

from chorus.models import Observation, Pi05Model
from chorus.models.pi05.guidance import Inpainting, soft_mask
from chorus.policy import ObservationError, Policy, Query
from chorus.serving.server import PolicyServer
from chorus.training.presets import get_preset
from chorus.training.trainer import train

SLOTS = ("top", "wrist")


def test_soft_mask_follows_the_paper() -> None:
    w = soft_mask(3, 10, 16)
    assert w[:3].tolist() == [1.0, 1.0, 1.0] and w[10:].abs().sum() == 0
    i = torch.arange(3, 10, dtype=torch.float32)
    c = (10 - i) / (10 - 3 + 1)
    torch.testing.assert_close(w[3:10], c * (torch.exp(c) - 1) / (math.e - 1))
    assert (w[3:10].diff() < 0).all() and 0 < w[9] < w[3] < 1  # decays over the overlap
    assert soft_mask(0, 0, 8).abs().sum() == 0  # no plan: no guidance
    with pytest.raises(ValueError):
        soft_mask(5, 4, 16)


def _case(model: Pi05Model, delays: list[int], overlaps: list[int], beta: float = 5.0, dims: int = 7):
    cfg = model.config
    b, h, a = len(delays), cfg.action_horizon, cfg.action_dim
    g = torch.Generator().manual_seed(1)
    obs = Observation.fake(cfg, batch_size=b, slots=SLOTS, seed=3)
    noise = torch.randn(b, h, a, generator=g)
    target = torch.randn(b, h, a, generator=g)
    dim_mask = (torch.arange(a) < dims).float()
    weights = torch.stack([soft_mask(d, o, h) for d, o in zip(delays, overlaps, strict=True)])[..., None] * dim_mask
    target = target * (weights > 0)
    return obs, noise, Inpainting(target, weights, torch.tensor(delays), max_guidance=beta)


def _take(obs: Observation, inp: Inpainting, i: int) -> tuple[Observation, Inpainting]:
    one = Observation(obs.images and {k: v[i : i + 1] for k, v in obs.images.items()},
                      {k: v[i : i + 1] for k, v in obs.image_masks.items()},
                      obs.tokens[i : i + 1], obs.token_mask[i : i + 1])  # fmt: skip
    return one, Inpainting(inp.target[i : i + 1], inp.weights[i : i + 1], inp.delay[i : i + 1], inp.max_guidance)


def test_frozen_prefix_comes_back_exactly(dummy_model: Pi05Model) -> None:
    assert dummy_model.config.action_horizon == 8  # the cases below are laid out on it
    obs, noise, inp = _case(dummy_model, [2, 0, 3], [6, 5, 8])
    out = dummy_model.sample_actions(obs, noise=noise, inpaint=inp)
    for i, d in enumerate([2, 0, 3]):
        assert torch.equal(out[i, :d], inp.target[i, :d])
        assert not torch.allclose(out[i, d : d + 1], inp.target[i, d : d + 1])


def test_guidance_weight_zero_is_the_plain_sampler(dummy_model: Pi05Model) -> None:
    obs, noise, inp = _case(dummy_model, [0, 2], [5, 6], beta=0.0)
    plain = dummy_model.sample_actions(obs, noise=noise)
    out = dummy_model.sample_actions(obs, noise=noise, inpaint=inp)
    assert torch.equal(out[0], plain[0])  # no frozen actions: exactly today's sampler
    assert torch.equal(out[1, 2:], plain[1, 2:]) and torch.equal(out[1, :2], inp.target[1, :2])


def test_a_batch_with_mixed_delays_equals_its_queries_one_at_a_time(dummy_model: Pi05Model) -> None:
    delays, overlaps = [1, 0, 3, 0], [5, 7, 8, 0]  # the last: a robot with no chunk running
    obs, noise, inp = _case(dummy_model, delays, overlaps)
    both = dummy_model.sample_actions(obs, noise=noise, inpaint=inp)
    for i in range(len(delays)):
        o, p = _take(obs, inp, i)
        alone = dummy_model.sample_actions(o, noise=noise[i : i + 1], inpaint=p)
        torch.testing.assert_close(both[i : i + 1], alone, rtol=1e-5, atol=1e-5)
    plain = dummy_model.sample_actions(obs, noise=noise)
    torch.testing.assert_close(both[3], plain[3], rtol=1e-5, atol=1e-5)  # W = 0: unguided in the same batch


def test_guidance_pulls_the_overlap_towards_the_running_chunk(dummy_model: Pi05Model) -> None:
    obs, noise, inp = _case(dummy_model, [1, 1], [6, 6])
    plain = dummy_model.sample_actions(obs, noise=noise)
    guided = dummy_model.sample_actions(obs, noise=noise, inpaint=inp)
    soft = inp.weights.clone()
    soft[:, :1] = 0  # beyond the frozen prefix, where only guidance can act

    def err(x: torch.Tensor) -> float:
        return float((soft * (x - inp.target)).abs().sum())

    assert err(guided) < 0.7 * err(plain)
    assert torch.allclose(guided[:, 6:], plain[:, 6:], atol=0.5)  # beyond the plan it is left mostly alone


# ------------------------------------------------------------------------------- the executor's side
class Recorder:
    """Answers each request with ``chunk_for(q)`` ``delay`` ticks later and keeps what it was sent."""

    def __init__(self, delay: int) -> None:
        self.delay, self.pending, self.sent = delay, None, []

    @property
    def busy(self) -> bool:
        return self.pending is not None

    def submit(self, obs, tick: int) -> None:
        self.pending = tick
        self.sent.append((tick, obs))

    def poll(self, tick: int):
        if self.pending is None or tick < self.pending + self.delay:
            return None
        q, self.pending = self.pending, None
        return chunk_for(q), q


def chunk_for(q: int, h: int = 12) -> np.ndarray:
    return np.stack([q + np.arange(h, dtype=np.float32), -(q + np.arange(h, dtype=np.float32))], axis=1)


def test_rtc_executor_sends_the_running_chunk_from_the_query_tick_and_its_delay() -> None:
    req = Recorder(delay=2)
    ex = ChunkExecutor(req, hz=10, execute=6, low=[-100] * 2, high=[100] * 2, expected_latency_s=0.2, stitch="rtc")
    for _ in range(20):
        ex.tick({"state": np.zeros(2)})
    (q0, first), (q1, second) = req.sent[:2]
    assert "prev_actions" not in first  # nothing running yet
    np.testing.assert_array_equal(second["prev_actions"], chunk_for(q0)[q1 - q0 :])
    assert second["delay"] == 2 and second["state"].shape == (2,)
    assert ex.stats.switch_ticks[:2] == [q1 + 2, req.sent[2][0] + 2]  # each replacement starts on arrival
    plain = Recorder(delay=2)
    ex2 = ChunkExecutor(plain, hz=10, execute=6, low=[-100] * 2, high=[100] * 2, expected_latency_s=0.2)
    for _ in range(20):
        ex2.tick({})
    assert all("prev_actions" not in obs for _, obs in plain.sent) and ex2.stitch == "none"
    with pytest.raises(ValueError, match="stitch"):
        ChunkExecutor(plain, hz=10, execute=6, low=[0], high=[1], stitch="smooth")
    with pytest.raises(ValueError, match="blend"):
        ChunkExecutor(plain, hz=10, execute=6, low=[0], high=[1], stitch="blend")


# ------------------------------------------------------------------------------ the policy and server
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("rtc") / "runs"
    cfg = get_preset("debug").replace(exp_name="r", runs_dir=str(runs), num_steps=1, val_every=0, save_every=1)
    return train(cfg, show_progress=False).checkpoint


def _obs(pol: Policy, robot: str, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    spec = pol.robots[robot].spec
    images = {c.name: rng.integers(0, 255, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras}
    return {"images": images, "state": rng.normal(size=spec.state_dim).astype(np.float32)}


def test_policy_answers_with_the_frozen_prefix_in_robot_units(checkpoint: Path) -> None:
    pol = Policy.load(checkpoint)
    for robot in ("kinova", "yam"):
        obs = _obs(pol, robot)
        running = pol.infer(robot, _obs(pol, robot, seed=5))[3:]  # another plan, from 3 ticks ago
        out = pol.infer(robot, {**obs, "prev_actions": running, "delay": 4})
        np.testing.assert_allclose(out[:4], running[:4], atol=1e-4)
        assert not np.allclose(out[4:], pol.infer(robot, obs)[4:], atol=1e-4)  # guided beyond the prefix
    zero = Policy.load(checkpoint, max_guidance=0.0)
    obs = _obs(zero, "yam")
    running = zero.infer("yam", _obs(zero, "yam", seed=5))
    np.testing.assert_allclose(zero.infer("yam", {**obs, "prev_actions": running, "delay": 0}),
                               zero.infer("yam", obs), atol=1e-5)  # fmt: skip
    bad = [({"prev_actions": running}, "both"), ({"prev_actions": running[:, :3], "delay": 1}, r"\(L, 7\)"),
           ({"prev_actions": running, "delay": len(running) + 1}, "delay"),
           ({"prev_actions": np.zeros((pol.horizon + 1, 7)), "delay": 1}, "horizon"),
           ({"prev_actions": running * np.nan, "delay": 1}, "NaN"),
           ({"prev_actions": running, "delay": 1.5}, "integer")]  # fmt: skip
    for extra, why in bad:
        with pytest.raises(ObservationError, match=why):
            pol.check("yam", {**obs, **extra})


def test_server_batches_robots_with_different_delays_as_one_at_a_time(checkpoint: Path) -> None:
    pol = Policy.load(checkpoint)
    plan_k, plan_y = pol.infer("kinova", _obs(pol, "kinova", 7)), pol.infer("yam", _obs(pol, "yam", 8))
    queries = [
        Query("kinova", {**_obs(pol, "kinova", 1), "prev_actions": plan_k[2:], "delay": 3}),
        Query("yam", _obs(pol, "yam", 2)),
        Query("yam", {**_obs(pol, "yam", 3), "prev_actions": plan_y[:5], "delay": 1}),
    ]
    both = pol.infer_batch(queries)
    for q, b in zip(queries, both, strict=True):
        np.testing.assert_allclose(b, pol.infer(q.robot, q.obs), atol=1e-5)
    srv = PolicyServer(pol, port=0, max_batch=8, window_ms=50.0)
    port = srv.start_in_thread()
    try:
        with PolicyClient("127.0.0.1", port, robot="kinova") as c:
            assert c.metadata["stitching"]["keys"] == ["prev_actions", "delay"]
            np.testing.assert_allclose(c.request(queries[0].obs), both[0], atol=1e-5)
    finally:
        srv.stop()


# ------------------------------------------------------------------------------- the simulated sweep
def test_latency_model_members_stall_and_keys() -> None:
    from chorus.runtime.settings import EvalSettings, LatencyModel, settings_key

    rng = np.random.default_rng(0)
    lat = LatencyModel(inference_ms=50.0, network_ms={"kinova": 400.0, "arx": 100.0})
    assert lat.delay_s(("arx",), 0.0, rng) == pytest.approx(0.15)
    assert lat.delay_s(("arx", "kinova"), 0.0, rng) == pytest.approx(0.45)  # a gathered query: its latest member
    stall = LatencyModel(inference_ms=100.0, stall_robot="kinova", stall_at_s=3.0, stall_s=2.0)
    assert stall.delay_s(("kinova",), 1.0, rng) == pytest.approx(0.1)  # before the outage
    assert stall.delay_s(("kinova",), 2.95, rng) == pytest.approx(5.0 + 0.1 - 2.95)  # in flight when it went down
    assert stall.delay_s(("kinova",), 4.0, rng) == pytest.approx(1.1)  # sent during it
    assert stall.delay_s(("arx",), 4.0, rng) == pytest.approx(0.1)  # another robot's link is up
    assert stall.delay_s(("arx", "kinova"), 4.0, rng) == pytest.approx(1.1)  # the centralized query waits
    # settings added later are keyed only away from their defaults: the cells measured before stay valid
    key = settings_key(EvalSettings())
    assert "stitch" not in key and "start_delay_s" not in key and "stall_s" not in key["latency"]
    assert "blind" not in key and settings_key(EvalSettings(blind=("kinova",)))["blind"] == ["kinova"]
    assert settings_key(EvalSettings(stitch="rtc"))["stitch"] == "rtc"
    with pytest.raises(Exception, match="blend"):
        EvalSettings(stitch="blend")


def test_boundary_jumps_measure_the_switch_ticks_only() -> None:
    from chorus.runtime.rollout import boundary_jumps

    cmds = [np.array([0.01 * k, 0.0, 0.0]) for k in range(20)]  # a steady ramp on dim 0; dim 2 a gripper
    for k in range(10, 20):
        cmds[k] = cmds[k] + np.array([0.5, 0.0, 1.0])  # a new chunk at tick 10 starts 0.5 further
    out = boundary_jumps(cmds, [10], low=np.array([0, 0, 0]), high=np.array([2, 1, 1]), grippers=[2])
    assert out["switch_jump"] == [pytest.approx((0.5 + 0.01) / 2)]  # fraction of dim 0's range; gripper ignored
    assert out["switch_accel"] == [pytest.approx(0.5 / 2)]
    assert out["other_jump"] == [pytest.approx(0.01 / 2)]


def test_async_experiment_runs_stitching_for_chorus_only() -> None:
    from chorus.eval.harness import HarnessSettings, experiment_cells
    from chorus.eval.protocol import get_experiment
    from chorus.runtime.settings import EvalSettings

    exp = get_experiment("async")
    cells = experiment_cells(exp, HarnessSettings(seeds=2))
    by = {(c.method, c.variant.name) for c in cells}
    assert ("chorus", "both_500ms_rtc") in by and ("centralized_down", "both_500ms_rtc") not in by
    assert ("centralized_down", "kinova_stall_2s") in by and len(cells) == 2 * (9 + 7)
    base = EvalSettings()
    rtc = next(c for c in cells if c.variant.name == "both_500ms_rtc").settings(base)
    assert rtc.stitch == "rtc" and rtc.latency.network_ms == {"kinova": 500.0, "arx": 500.0}
    assert rtc.latency.inference_ms == base.latency.inference_ms  # changed on the base, not replaced
    late = next(c for c in cells if c.variant.name == "kinova_late_1.5s").settings(base)
    assert late.start_delay_s == {"kinova": 1.5}


def test_a_sweep_naming_a_robot_the_task_lacks_is_a_one_line_error() -> None:
    from chorus.errors import ChorusError
    from chorus.runtime.rollout import run_rollout
    from chorus.runtime.settings import EvalSettings, LatencyModel

    def never(_name: str):
        raise AssertionError("no client should be made")

    for s in (EvalSettings(start_delay_s={"yam": 1.0}), EvalSettings(latency=LatencyModel(stall_robot="kinnova"))):
        with pytest.raises(ChorusError, match="not in task 'basket_lift'"):
            run_rollout("basket_lift", never, s, seed=0)


def test_real_time_chunking_against_a_server_that_cannot_is_refused_before_the_episode() -> None:
    from chorus.errors import ChorusError
    from chorus.runtime.rollout import run_rollout
    from chorus.runtime.settings import EvalSettings

    class NoStitching:  # a server's metadata without the "stitching" entry (a diffusion policy's)
        def __init__(self) -> None:
            self.metadata = {"robots": {}}

        def close(self) -> None:
            pass

    with pytest.raises(ChorusError, match="does not take real-time chunking"):
        run_rollout("basket_lift", lambda _n: NoStitching(), EvalSettings(stitch="rtc"), seed=0)
