import json

import pytest
from PIL import Image

from chorus.demo import MARKER, run_demo
from chorus.errors import ChorusError


def test_demo_runs_end_to_end_and_shows_its_work(tmp_path):
    out = tmp_path / "demo"
    summary = run_demo(out, episodes=2, batch_size=8, num_workers=0)
    assert summary["robot_counts"] == {"kinova": 120, "yam": 240}  # 2 episodes x 4 s at 15 and 30 Hz
    assert summary["shares"] == {"kinova": 0.5, "yam": 0.5}
    assert sum(summary["drawn"].values()) == 64
    assert summary["centralized_samples"]["upsample"] > summary["centralized_samples"]["downsample"]
    for name in ("batch.png", "timeline.png"):
        with Image.open(out / name) as img:
            assert img.size[0] > 300
            assert img.size[1] > 300
    assert json.loads((out / "summary.json").read_text())["tuples"] == 360
    # A second run replaces its own earlier output...
    run_demo(out, episodes=1, batch_size=4, num_workers=0)
    # ...but never a directory it did not write.
    (out / MARKER).unlink()
    with pytest.raises(ChorusError, match="not written by `chorus demo`"):
        run_demo(out, episodes=1, batch_size=4, num_workers=0)
