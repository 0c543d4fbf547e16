import json

import pytest
from PIL import Image

from chorus.data.tour import MARKER, run_tour
from chorus.errors import ChorusError


def test_tour_runs_end_to_end_and_shows_its_work(tmp_path):
    out = tmp_path / "tour"
    summary = run_tour(out, episodes=2, batch_size=8, num_workers=0)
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
    run_tour(out, episodes=1, batch_size=4, num_workers=0)
    # ...but never a directory it did not write.
    (out / MARKER).unlink()
    with pytest.raises(ChorusError, match="not written by `chorus data tour`"):
        run_tour(out, episodes=1, batch_size=4, num_workers=0)


@pytest.mark.slow
def test_tour_default_configuration_with_worker_processes(tmp_path):
    """What `chorus data tour` runs by default: 8 episodes, batches of 32 through two DataLoader workers."""
    summary = run_tour(tmp_path / "tour", episodes=8, batch_size=32, num_workers=2)
    assert summary["robot_counts"] == {"kinova": 480, "yam": 960}
    drawn = summary["drawn"]
    assert sum(drawn.values()) == 256
    assert abs(drawn["kinova"] / 256 - 0.5) < 0.1  # balanced sampler across a 15 Hz and a 30 Hz robot
