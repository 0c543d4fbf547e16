"""The model end of the pipeline, fed by the data layer: tuples -> tokens and images -> loss and actions."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from chorus.data.sampler import make_dataloader
from chorus.data.stats import compute_team_stats
from chorus.data.team import TeamDataset
from chorus.data.tuples import TeamTupleDataset, TupleConfig
from chorus.errors import ChorusError
from chorus.models import Pi05Model, get_model_config
from chorus.models.inputs import ModelInputs, image_to_model, resize_with_pad
from chorus.models.tokenizer import OfflineTokenizer

from .conftest import randomize_


def test_letterbox_keeps_aspect_and_pads_black() -> None:
    img = torch.full((1, 12, 16, 3), 255, dtype=torch.uint8)
    out = image_to_model(img, 32)
    assert out.shape == (1, 3, 32, 32)
    assert torch.all(out[:, :, 4:28] > 0.99)  # 12x16 -> 24x32 in the middle
    assert torch.all(out[:, :, :4] == -1) and torch.all(out[:, :, 28:] == -1)
    same = torch.rand(2, 3, 32, 32)
    assert resize_with_pad(same, 32) is same
    with pytest.raises(ChorusError, match="uint8"):
        image_to_model(torch.zeros(1, 8, 8, 3), 32)


def test_team_tuples_through_the_model(toy_team: Path) -> None:
    cfg = get_model_config("pi05_dummy")
    team = TeamDataset(toy_team)
    ds = TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=cfg.action_horizon, image_hw=(24, 32)))
    raw = next(iter(make_dataloader(ds, batch_size=6, seed=0)))
    inputs = ModelInputs(cfg)
    batch = inputs(raw)
    assert batch.obs.images["top"].shape == (6, 3, 32, 32)
    # Only a robot's real state dims enter its prompt: count the number tokens after "State:".
    tok = inputs.tokenizer
    assert isinstance(tok, OfflineTokenizer)
    for i in range(6):
        ids = batch.obs.tokens[i][batch.obs.token_mask[i]].tolist()
        numbers = [t for t in ids if tok._NUMBERS <= t < tok._WORDS]
        assert len(numbers) == int(raw["state_dim_mask"][i].sum())
        assert ids[0] == tok.bos_id
    robots = set(raw["robot"])
    assert len(robots) == 2  # both robots in one batch: prompts differ by identity
    model = randomize_(Pi05Model(cfg))
    noise, tau = torch.randn_like(batch.actions), torch.rand(6)
    loss = model.compute_loss(batch, noise=noise, time=tau)
    assert loss.shape == (6,) and torch.isfinite(loss).all()
    # Cutting all-padding prompt columns changes the work, not the result.
    full = ModelInputs(cfg, trim_padding=False)(raw)
    assert full.obs.tokens.shape[1] == cfg.max_token_len > batch.obs.tokens.shape[1]
    torch.testing.assert_close(model.compute_loss(full, noise=noise, time=tau), loss)
    assert model.sample_actions(batch.obs).shape == (6, cfg.action_horizon, 32)


def test_horizon_mismatch_is_a_clear_error(toy_team: Path) -> None:
    cfg = get_model_config("pi05_dummy")
    team = TeamDataset(toy_team)
    ds = TeamTupleDataset(team, compute_team_stats(team), TupleConfig(horizon=5, image_hw=(32, 32)))
    raw = next(iter(make_dataloader(ds, batch_size=2)))
    with pytest.raises(ChorusError, match="cut tuples with the model's action_horizon"):
        ModelInputs(cfg)(raw)
