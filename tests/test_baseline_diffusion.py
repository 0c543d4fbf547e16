"""The diffusion-policy baseline: its parts behave, and it learns a chunk it is shown."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chorus.baselines.diffusion.model import (
    ConditionalUnet1D,
    DiffusionConfig,
    DiffusionPolicy,
    NoiseSchedule,
    SpatialSoftmax,
)


def small(**kw) -> DiffusionConfig:
    base = {"action_dim": 3, "state_dim": 2, "cameras": ("top",), "image_size": 16, "horizon": 8,
            "encoder_channels": (8, 8, 8), "keypoints": 4, "unet_channels": (16, 32), "step_embed_dim": 16,
            "groups": 4}  # fmt: skip
    return DiffusionConfig(**{**base, **kw})


def test_spatial_softmax_finds_the_bright_spot() -> None:
    ss = SpatialSoftmax(1, 1)
    with torch.no_grad():
        ss.proj.weight.fill_(50.0)
        ss.proj.bias.zero_()
    x = torch.zeros(1, 1, 9, 9)
    x[0, 0, 2, 6] = 1.0  # row 2 (y), column 6 (x)
    kx, ky = ss(x)[0].tolist()
    assert abs(kx - (-1 + 2 * 6 / 8)) < 0.02 and abs(ky - (-1 + 2 * 2 / 8)) < 0.02


def test_ddim_with_a_perfect_noise_model_returns_the_data() -> None:
    pol = DiffusionPolicy(small())
    x0 = torch.linspace(-0.8, 0.8, 8)[None, :, None].repeat(1, 1, 3)
    ac = pol.schedule.alphas_cumprod

    class Oracle(torch.nn.Module):
        def forward(self, x, t, cond):
            a = ac[t].view(-1, 1, 1)
            return (x - a.sqrt() * x0) / (1 - a).sqrt()

    pol.unet = Oracle()
    out = pol.sample({"top": torch.zeros(1, 2, 3, 16, 16)}, torch.zeros(1, 2, 2))
    assert torch.allclose(out, x0, atol=1e-5)


def test_schedule_goes_from_data_to_noise() -> None:
    s = NoiseSchedule(100)
    a = s.alphas_cumprod
    assert a[0] > 0.99 and a[-1] < 1e-3 and bool((a[1:] < a[:-1]).all())
    assert s.ddim_timesteps(10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]


def test_unet_keeps_the_chunk_shape_and_uses_the_condition() -> None:
    cfg = small()
    net = ConditionalUnet1D(cfg)
    x, t = torch.randn(2, cfg.horizon, cfg.action_dim), torch.tensor([3, 50])
    c1, c2 = torch.zeros(2, cfg.cond_dim), torch.ones(2, cfg.cond_dim)
    y = net(x, t, c1)
    assert y.shape == x.shape and not torch.allclose(y, net(x, t, c2))


def test_it_learns_a_chunk_per_observation() -> None:
    torch.manual_seed(0)
    cfg = small(sample_steps=20)
    pol = DiffusionPolicy(cfg)
    # Two observations: a bright square top-left, or bottom-right (GroupNorm would erase a mere
    # difference in overall brightness), each with its own action chunk to learn.
    img = torch.full((2, 2, 3, 16, 16), -1.0)
    img[0, :, :, 1:6, 1:6] = 1.0
    img[1, :, :, 10:15, 10:15] = 1.0
    images = {"top": img}
    state = torch.zeros(2, 2, 2)
    target = torch.stack([torch.linspace(-0.8, 0.8, 8)[:, None].repeat(1, 3), torch.full((8, 3), -0.5)])
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-3)
    losses = []
    for _ in range(500):  # 8 (noise, step) draws per observation per update
        loss = pol.compute_loss({"top": img.repeat(8, 1, 1, 1, 1)}, state.repeat(8, 1, 1), target.repeat(8, 1, 1))
        losses.append(float(loss.mean().detach()))
        opt.zero_grad()
        loss.mean().backward()
        opt.step()
    assert sum(losses[-25:]) < 0.15 * sum(losses[:25])
    pol.eval()
    out = pol.sample(images, state, noise=torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(1)))
    assert out.shape == (2, 8, 3)
    own = (out - target).abs().mean(dim=(1, 2))
    swapped = (out - target.flip(0)).abs().mean(dim=(1, 2))
    assert (own < 0.15).all() and (own < 0.5 * swapped).all(), (own, swapped)  # each gets its own chunk back


def test_padded_steps_do_not_count() -> None:
    torch.manual_seed(0)
    pol = DiffusionPolicy(small())
    images = {"top": torch.rand(2, 2, 3, 16, 16) * 2 - 1}
    state = torch.zeros(2, 2, 2)
    actions, noise, t = torch.randn(2, 8, 3), torch.randn(2, 8, 3), torch.tensor([10, 60])
    pad = torch.zeros(2, 8, dtype=torch.bool)
    pad[0, 5:] = True  # the first chunk ran past its episode's end after 5 steps
    loss = pol.compute_loss(images, state, actions, pad, noise=noise, t=t)
    with torch.no_grad():
        pred = pol.unet(pol.schedule.add_noise(actions, noise, t), t, pol.condition(images, state))
    per_step = (pred - noise).square().mean(dim=-1)  # (2, 8)
    assert torch.allclose(loss, torch.stack([per_step[0, :5].mean(), per_step[1].mean()]), atol=1e-6)


# ------------------------------------------------------------------------ data, checkpoint, serving
@pytest.fixture
def team_with_stats(toy_team):
    from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats
    from chorus.data.team import TeamDataset

    save_stats(toy_team / NORM_STATS_NAME, compute_team_stats(TeamDataset(toy_team)))
    return toy_team


def test_history_repeats_the_first_frame_and_follows_the_robot_rate(team_with_stats) -> None:
    from chorus.baselines.diffusion.data import robot_datasets

    train, _, stats = robot_datasets(
        team_with_stats, "yam", horizon=8, image_size=16, n_obs_steps=2, val_fraction=0.0, seed=0
    )
    pipe = train.tuples.pipelines[train.tuples.team.robots[1].index]
    ep = train.tuples.team.robots[1].dataset.episode(train.tuples.robot_episodes["yam"][0])
    first, later = train[0], train[5]
    assert first["images"]["top"].shape == (2, 3, 16, 16) and first["actions"].shape == (8, train.spec.action_dim)
    assert torch.equal(first["state"][0], first["state"][1])  # before the episode: the first frame again
    want = [pipe.state_norm.normalize(ep.state[k]) for k in (4, 5)]  # frames k-1, k of the YAM's own stream
    assert torch.allclose(later["state"], torch.from_numpy(np.stack(want)))
    assert float(later["images"]["top"].min()) >= -1.0 and float(later["images"]["top"].max()) <= 1.0
    assert len(train) == ep.length * len(train.tuples.robot_episodes["yam"])  # only the YAM's own frames
    assert stats.action.dim == train.spec.action_dim == 7  # the toy YAM: an arm without base


def _history_obs(spec, n: int, rng) -> dict:
    return {
        "images": {c.name: rng.integers(0, 255, (n, c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras},
        "state": rng.normal(size=(n, spec.state_dim)).astype(np.float32),
    }


def test_trained_checkpoint_serves_through_the_chorus_server(team_with_stats, tmp_path) -> None:
    from chorus_client import ObservationHistory, PolicyClient

    from chorus.baselines.diffusion.policy import DiffusionRobots
    from chorus.baselines.diffusion.train import DiffusionTrainConfig, load_diffusion, train_diffusion
    from chorus.errors import ChorusError
    from chorus.eval.methods import method_of_checkpoint
    from chorus.policy import ObservationError, Query
    from chorus.serving.server import PolicyServer

    cfg = DiffusionTrainConfig(steps=3, batch_size=4, image_size=16, horizon=8, warmup_steps=1, log_every=1)
    ckpt = train_diffusion(team_with_stats, "kinova", tmp_path / "kinova", cfg)
    _, card, _, meta = load_diffusion(ckpt)
    assert card.name == "kinova" and meta["model"]["n_obs_steps"] == 2 and len(meta["losses"]) == 3
    assert len((ckpt / "metrics.jsonl").read_text().splitlines()) == 3
    method = method_of_checkpoint(ckpt)
    assert method.name == "diffusion"
    policy = method.load(ckpt, noise_scale=1.0)
    assert isinstance(policy, DiffusionRobots)
    spec = card.spec
    rng = np.random.default_rng(0)
    obs = _history_obs(spec, 2, rng)
    noise = torch.randn(1, 8, spec.action_dim, generator=torch.Generator().manual_seed(0))
    a = policy.infer("kinova", obs, noise=noise)
    assert a.shape == (8, spec.action_dim)
    assert np.all(a <= spec.action_high + 1e-6) and np.all(a >= spec.action_low - 1e-6)  # clipped (float32)
    with pytest.raises(ObservationError, match=r"must be uint8 \(2, "):  # one frame where two are due
        policy.check("kinova", {"images": {k: v[0] for k, v in obs["images"].items()}, "state": obs["state"][0]})
    policy.check("kinova", {**obs, "prompt": card.task})  # openpi's clients send the task they run
    with pytest.raises(ObservationError, match="takes no language"):
        policy.check("kinova", {**obs, "prompt": "fold the towel"})
    server = PolicyServer(policy, port=0)
    port = server.start_in_thread()
    try:
        with PolicyClient("127.0.0.1", port, robot="kinova") as c:
            assert c.spec["n_obs_steps"] == 2 and c.spec["horizon"] == 8
            hist = ObservationHistory(c.spec["n_obs_steps"])
            hist.push({"images": {k: v[0] for k, v in obs["images"].items()}, "state": obs["state"][0]})
            hist.push({"images": {k: v[1] for k, v in obs["images"].items()}, "state": obs["state"][1]})
            served = c.request(hist.stacked())
        batch = policy.infer_batch([Query("kinova", obs)] * 2)
        assert served.shape == (8, spec.action_dim) and all(b.shape == served.shape for b in batch)
    finally:
        server.stop()
    still = method.load(ckpt)  # the default, 0: DDIM from the origin, one chunk per observation
    assert still.metadata()["noise_scale"] == 0.0
    first, again = still.infer_batch([Query("kinova", obs)] * 2)
    assert np.allclose(first, again, atol=1e-5)  # (a batch of two: the same up to float rounding)
    # A batch of two against a batch of one: the same chunk up to float rounding, which depends on the
    # CPU's vector width (3e-6 measured on an AVX-512 host); a wrong noise would move it by ~1e-1.
    assert np.allclose(first, policy.infer("kinova", obs, noise=torch.zeros(1, 8, spec.action_dim)), atol=1e-5)
    (ckpt / "COMPLETE").unlink()
    with pytest.raises(ChorusError, match="not a complete diffusion-policy checkpoint"):
        load_diffusion(ckpt)


def test_the_normalisation_floor_travels_with_the_diffusion_checkpoint(team_with_stats, tmp_path) -> None:
    import json

    from chorus.baselines.diffusion.policy import DiffusionRobots
    from chorus.baselines.diffusion.train import META, DiffusionTrainConfig, load_diffusion, train_diffusion
    from chorus.transforms import MIN_SCALE, Normalizer

    _, _, stats, _ = load_diffusion(
        train_diffusion(
            team_with_stats,
            "kinova",
            tmp_path / "probe",
            DiffusionTrainConfig(steps=1, batch_size=2, image_size=16, horizon=8, warmup_steps=1),
        )
    )
    default = Normalizer.from_stats(stats.state)
    floor = float(default.scale.max()) + 1.0  # above every dim's spread: every dim is only shifted
    cfg = DiffusionTrainConfig(steps=1, batch_size=2, image_size=16, horizon=8, warmup_steps=1, min_spread=floor)
    ckpt = train_diffusion(team_with_stats, "kinova", tmp_path / "kinova", cfg)
    meta = json.loads((ckpt / META).read_text())
    assert meta["train"]["min_spread"] == floor
    state_norm, action_norm = DiffusionRobots([ckpt]).norms["kinova"]
    assert np.all(state_norm.scale == 1.0) and np.all(action_norm.scale == 1.0)
    assert not np.all(default.scale == 1.0)  # the default scales some of the kinova's dims
    # the training statistics are kept too: `chorus eval gripper` resets a state group to their mean
    assert np.array_equal(DiffusionRobots([ckpt]).stats["kinova"].state.mean, stats.state.mean)
    del meta["train"]["min_spread"]  # a checkpoint from before the floor was recorded
    (ckpt / META).write_text(json.dumps(meta))
    state_norm, _ = DiffusionRobots([ckpt]).norms["kinova"]
    assert np.array_equal(state_norm.scale, Normalizer.from_stats(stats.state, min_spread=MIN_SCALE).scale)


def test_a_finished_robot_is_recognised_only_for_its_own_data_and_settings(team_with_stats, tmp_path) -> None:
    """What lets the harness resume a two-robot diffusion cell without retraining the robot it finished."""
    import dataclasses

    from chorus.baselines.diffusion.train import DiffusionTrainConfig, finished_with, train_diffusion

    cfg = DiffusionTrainConfig(steps=1, batch_size=2, image_size=16, horizon=8, warmup_steps=1)
    ckpt = train_diffusion(team_with_stats, "kinova", tmp_path / "kinova", cfg)
    assert finished_with(ckpt, team_with_stats, cfg)
    assert not finished_with(ckpt, team_with_stats, dataclasses.replace(cfg, steps=2))  # another budget
    assert not finished_with(ckpt, tmp_path / "other_team", cfg)  # other demonstrations
    assert not finished_with(tmp_path / "yam", team_with_stats, cfg)  # never trained
    (ckpt / "COMPLETE").unlink()  # interrupted while saving
    assert not finished_with(ckpt, team_with_stats, cfg)
