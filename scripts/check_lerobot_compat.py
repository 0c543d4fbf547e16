"""Load a CHORUS robot dataset with LeRobot itself and compare every frame with CHORUS's reader.

Run it in an environment that has LeRobot (>= 0.4, the first with v3.0 datasets) and CHORUS:

    python scripts/check_lerobot_compat.py [--team DIR] [--video-backend pyav|torchcodec]

Without --team it writes a toy team first. It exits non-zero on the first difference.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--team", type=Path, default=None)
    parser.add_argument("--video-backend", default="pyav", help="LeRobot's decoder: pyav or torchcodec")
    args = parser.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from chorus.data.synthetic import write_synthetic_team
    from chorus.data.team import TeamDataset
    from chorus.data.video import decode_all

    team_root = args.team or write_synthetic_team(
        Path(tempfile.mkdtemp()) / "team", episodes=3, seconds=1.0, image_size=32
    )
    team = TeamDataset(team_root)
    for robot in team.robots:
        ds = LeRobotDataset(repo_id=f"local/{robot.name}", root=robot.dataset.root, video_backend=args.video_backend)
        assert ds.num_episodes == robot.dataset.num_episodes, (ds.num_episodes, robot.dataset.num_episodes)
        assert ds.fps == robot.fps
        offset = 0
        for e in range(robot.dataset.num_episodes):
            ep = robot.dataset.episode(e)
            frames = {c: decode_all(sl.path, sl.from_timestamp, sl.to_timestamp) for c, sl in ep.videos.items()}
            for k in range(ep.length):
                item = ds[offset + k]
                assert int(item["episode_index"]) == e and int(item["frame_index"]) == k
                assert np.allclose(item["observation.state"].numpy(), ep.state[k])
                assert np.allclose(item["action"].numpy(), ep.action[k])
                assert item["task"] == ep.task
                for cam, fr in frames.items():
                    img = item[f"observation.images.{cam}"].numpy()  # (3, H, W) float in [0, 1]
                    ours = fr[k].transpose(2, 0, 1) / 255.0
                    assert np.abs(img - ours).max() < 2 / 255, (robot.name, e, k, cam)
            offset += ep.length
        print(f"{robot.name}: LeRobot read {ds.num_frames} frames in {ds.num_episodes} episodes, all equal")
    return 0


if __name__ == "__main__":
    sys.exit(main())
