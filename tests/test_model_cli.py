"""`chorus model configs | inspect | random`, and one-line errors for checkpoints that do not fit."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from tests.helpers import run


def test_configs_lists_sizes(capsys) -> None:
    code, out, _ = run(capsys, "model", "configs")
    assert code == 0
    assert "pi05_tiny" in out and "3.35B" in out  # π0.5: 3.35 B parameters, counted on the meta device


def test_random_then_inspect_each_layout(capsys, tmp_path: Path) -> None:
    for layout in ("openpi", "lerobot"):
        d = tmp_path / layout
        code, _, err = run(capsys, "model", "random", d, "--config", "pi05_dummy", "--layout", layout)
        assert code == 0, err
        code, out, _ = run(capsys, "model", "inspect", d)
        assert code == 0
        assert f"layout: {layout}" in out and "ok: every tensor fits" in out
        assert "552,416" in out  # total parameters of pi05_dummy
    code, _, err = run(capsys, "model", "random", tmp_path / "openpi")
    assert code == 2 and "not empty" in err


def test_inspect_reports_missing_and_bad_shapes(capsys, tmp_path: Path) -> None:
    d = tmp_path / "ck"
    assert run(capsys, "model", "random", d, "--config", "pi05_dummy", "--layout", "openpi")[0] == 0
    tensors = load_file(str(d / "model.safetensors"))
    del tensors["action_out_proj.weight"]
    save_file(tensors, str(d / "model.safetensors"))
    code, out, _ = run(capsys, "model", "inspect", d)
    assert code == 0 and "missing 1: action_out_proj.weight" in out and "does not fully fit" in out
    tensors["action_out_proj.weight"] = torch.zeros(7, 7)
    save_file(tensors, str(d / "model.safetensors"))
    code, _, err = run(capsys, "model", "inspect", d)
    assert code == 2
    assert err.count("\n") == 1 and "'action_out_proj.weight' has shape [7, 7]" in err
    code, _, err = run(capsys, "model", "inspect", tmp_path / "nowhere")
    assert code == 2 and "no such checkpoint directory" in err


def test_repatch_keeps_what_the_model_learned(capsys, tmp_path: Path) -> None:
    from chorus.models.pi05.model import Observation
    from chorus.models.weights import load_pretrained

    src = tmp_path / "p8"
    assert run(capsys, "model", "random", src, "--config", "pi05_dummy", "--seed", "3")[0] == 0
    code, out, err = run(capsys, "model", "repatch", src, tmp_path / "p16", "--patch-size", "16")
    assert code == 0, err
    assert "16 -> 4 tokens" in out
    old, _ = load_pretrained(src)
    new, report = load_pretrained(tmp_path / "p16")
    assert report.ok and new.config.vision.patch_size == 16 and new.config.vision.num_tokens == 4
    # A 16-px patch embeds as the mean of its four 8-px sub-patches' embeddings (no position term) ...
    img = torch.rand(2, 3, 32, 32) * 2 - 1
    with torch.no_grad():
        fine = old.vision.embeddings.patch_embedding(img)  # (2, W, 4, 4)
        coarse = new.vision.embeddings.patch_embedding(img)  # (2, W, 2, 2)
    torch.testing.assert_close(coarse, torch.nn.functional.avg_pool2d(fine, 2), atol=1e-5, rtol=1e-5)
    # ... its position embedding is the mean of theirs; all other weights are unchanged.
    pos8 = old.vision.embeddings.position_embedding.weight.detach().view(4, 4, -1)
    pos16 = new.vision.embeddings.position_embedding.weight.detach().view(2, 2, -1)
    torch.testing.assert_close(pos16[0, 1], pos8[0:2, 2:4].mean(dim=(0, 1)))
    torch.testing.assert_close(pos16[1, 0], pos8[2:4, 0:2].mean(dim=(0, 1)))
    o, n = old.state_dict(), new.state_dict()
    for k in o:
        if "vision.embeddings" not in k:
            assert torch.equal(o[k], n[k]), k
    actions = new.sample_actions(Observation.fake(new.config, batch_size=2, slots=("top", "wrist")))
    assert actions.shape == (2, new.config.action_horizon, 32) and torch.isfinite(actions).all()
    code, _, err = run(capsys, "model", "repatch", src, tmp_path / "p12", "--patch-size", "12")
    assert code == 2 and "not a multiple" in err


def test_restem_sees_below_a_patch_and_keeps_every_other_weight(capsys, tmp_path: Path) -> None:
    from chorus.models.pi05.model import Observation, set_precision
    from chorus.models.weights import load_pretrained, vision_from_shapes

    src = tmp_path / "plain"
    assert run(capsys, "model", "random", src, "--config", "pi05_dummy", "--seed", "3")[0] == 0  # 32 px, 8 px patches
    code, out, err = run(capsys, "model", "restem", src, tmp_path / "stem", "--stem", "8", "16")
    assert code == 0, err
    assert "then a 2 px patch conv (16 tokens per camera)" in out
    old, _ = load_pretrained(src)
    new, report = load_pretrained(tmp_path / "stem")  # config.json carries the stem
    v = new.config.vision
    assert report.ok and v.stem == (8, 16) and v.patch_size == 8 and v.num_tokens == old.config.vision.num_tokens
    shapes = {k: tuple(t.shape) for k, t in new.state_dict().items()}
    assert vision_from_shapes(shapes, num_heads=v.num_heads) == v  # and so do the weights alone
    assert shapes["vision.embeddings.stem.0.weight"] == (8, 3, 3, 3)
    assert shapes["vision.embeddings.patch_embedding.weight"] == (v.width, 16, 2, 2)
    o, n = old.state_dict(), new.state_dict()
    for k in o:
        if not k.startswith("vision.embeddings.patch_embedding"):
            assert torch.equal(o[k], n[k]), k  # position embeddings, tower layers, VLM, expert
    # A one-pixel change away from a token's border moves that token only (a token at column t sees pixels
    # 8t-3 .. 8t+7 through the stem), and two pixels of the same 8 px patch move it differently.
    img = torch.rand(1, 3, 32, 32) * 2 - 1
    emb = new.vision.embeddings
    with torch.no_grad():
        base = emb(img)  # (1, 16, W)
        moved = []
        for y, x in ((9, 9), (12, 11)):  # both in the token at row 1, column 1
            poke = img.clone()
            poke[0, :, y, x] = 1.0
            moved.append((emb(poke) - base)[0])  # (16, W)
    for d in moved:
        assert d.abs().sum(-1).nonzero().flatten().tolist() == [5]
    assert not torch.allclose(moved[0][5], moved[1][5])
    actions = new.sample_actions(Observation.fake(new.config, batch_size=2, slots=("top", "wrist")))
    assert actions.shape == (2, new.config.action_horizon, 32) and torch.isfinite(actions).all()
    half = set_precision(new, "bfloat16")
    assert half.vision.embeddings.stem[0].weight.dtype == torch.float32  # as the patch conv
    code, _, err = run(capsys, "model", "restem", src, tmp_path / "deep", "--stem", "4", "4", "4", "4")
    assert code == 2 and "patch_size divisible by 16" in err and err.count("\n") == 1
    code, _, err = run(capsys, "model", "repatch", tmp_path / "stem", tmp_path / "p16", "--patch-size", "16")
    assert code == 2 and "convolutional stem" in err
