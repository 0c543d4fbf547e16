"""`chorus model configs | inspect | random`, and one-line errors for checkpoints that do not fit."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from chorus.cli import main


def run(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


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
