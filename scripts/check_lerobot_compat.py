"""LeRobot and CHORUS read the same datasets the same way: counts, every frame's values, action chunks.

Run it in an environment that has LeRobot (>= 0.4, the first with v3.0 datasets) and CHORUS; LeRobot is
never a dependency of CHORUS (docs/data.md):

    python scripts/check_lerobot_compat.py                      # a toy team written by CHORUS
    python scripts/check_lerobot_compat.py --team DIR           # every robot of a team
    python scripts/check_lerobot_compat.py --recording DIR ...  # datasets LeRobot wrote, through our reader
    python scripts/check_lerobot_compat.py --record OUT         # record two robots with LeRobot, then check them

For every dataset: episode and frame counts, then for every frame the episode and frame index, state,
the environment state where recorded, action, task text and camera images, and the action chunk of
``--horizon`` steps with its padding flags (LeRobot's ``action_is_pad`` from ``delta_timestamps``
against CHORUS's tuples). Differences are counted
and the first few printed; the exit code is 1 when any was found (checks are plain comparisons, not
``assert``, so they hold under ``python -O``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


class Differences:
    def __init__(self, show: int = 10) -> None:
        self.count, self.show = 0, show

    def check(self, ok: bool, what: str) -> None:
        if not ok:
            self.count += 1
            if self.count <= self.show:
                print(f"  DIFFERENT: {what}")


def check_dataset(root: Path, name: str, *, horizon: int, video_backend: str, diff: Differences) -> None:
    """Read one robot dataset with LeRobot and with CHORUS's reader and compare everything."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from chorus.data.lerobot_v3 import LeRobotV3Dataset
    from chorus.data.tuples import action_chunk
    from chorus.data.video import decode_all

    ours = LeRobotV3Dataset(root)
    deltas = {"action": [k / ours.fps for k in range(horizon)]}
    theirs = LeRobotDataset(repo_id=f"local/{name}", root=root, video_backend=video_backend, delta_timestamps=deltas)
    before = diff.count
    diff.check(
        theirs.num_episodes == ours.num_episodes, f"{name}: episodes {theirs.num_episodes} vs {ours.num_episodes}"
    )
    diff.check(theirs.num_frames == ours.num_frames, f"{name}: frames {theirs.num_frames} vs {ours.num_frames}")
    diff.check(theirs.fps == ours.fps, f"{name}: fps {theirs.fps} vs {ours.fps}")
    pads = 0
    offset = 0
    for e in range(min(ours.num_episodes, theirs.num_episodes)):
        ep = ours.episode(e)
        frames = {c: decode_all(sl.path, sl.from_timestamp, sl.to_timestamp) for c, sl in ep.videos.items()}
        for k in range(ep.length):
            if offset + k >= len(theirs):
                diff.check(False, f"{name}: LeRobot has no frame {offset + k}")
                break
            item = theirs[offset + k]
            where = f"{name} episode {e} frame {k}"
            diff.check(int(item["episode_index"]) == e and int(item["frame_index"]) == k, f"{where}: index")
            diff.check(np.allclose(item["observation.state"].numpy(), ep.state[k]), f"{where}: state")
            if ep.env_state is not None:  # privileged simulator state, where the dataset records it
                env = item.get("observation.environment_state")
                diff.check(env is not None and np.allclose(env.numpy(), ep.env_state[k]), f"{where}: environment state")
            chunk, is_pad = action_chunk(ep, k, horizon)
            their_pad = item["action_is_pad"].numpy().astype(bool)
            diff.check(np.array_equal(their_pad, is_pad), f"{where}: action_is_pad {their_pad} vs {is_pad}")
            real = ~is_pad  # LeRobot's padded steps repeat the edge action too; compare the real ones
            diff.check(np.allclose(item["action"].numpy()[real], chunk[real]), f"{where}: action chunk")
            pads += int(is_pad.sum())
            diff.check(item["task"] == ep.task, f"{where}: task {item['task']!r} vs {ep.task!r}")
            for cam, fr in frames.items():
                img = item[f"observation.images.{cam}"].numpy()  # (3, H, W) float in [0, 1]
                ok = k < len(fr) and np.abs(img - fr[k].transpose(2, 0, 1) / 255.0).max() < 2 / 255
                diff.check(ok, f"{where}: camera {cam}")
        offset += ep.length
    verdict = "all equal" if diff.count == before else f"{diff.count - before} differences"
    print(f"{name}: LeRobot read {theirs.num_frames} frames in {theirs.num_episodes} episodes "
          f"({pads} padded chunk steps at episode ends), {verdict}")  # fmt: skip


def record_with_lerobot(out: Path) -> list[Path]:
    """Two robots recorded by LeRobot's own writer: 7 dims at 10 fps and 10 dims at 30 fps, 64 px cameras,
    LeRobot's defaults (AV1, several episodes per file)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    roots = []
    rng = np.random.default_rng(0)
    for name, fps, dims in (("arx", 10, 7), ("yam", 30, 10)):
        cam = {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]}
        feats = {
            "observation.state": {"dtype": "float32", "shape": (dims,), "names": [f"s{i}" for i in range(dims)]},
            "action": {"dtype": "float32", "shape": (dims,), "names": [f"a{i}" for i in range(dims)]},
            "observation.images.top": cam,
            "observation.images.wrist": cam,
        }
        ds = LeRobotDataset.create(repo_id=f"local/{name}", fps=fps, features=feats, root=out / name, use_videos=True)
        for n in (2 * fps, 2 * fps + 5, 2 * fps + 2):
            for t in range(n):
                img = np.full((64, 64, 3), (23 * t) % 200 + 20, np.uint8)
                ds.add_frame({"observation.state": rng.normal(size=dims).astype(np.float32),
                              "action": rng.normal(size=dims).astype(np.float32),
                              "observation.images.top": img, "observation.images.wrist": img,
                              "task": "lift the basket"})  # fmt: skip
            ds.save_episode()
        ds.finalize()
        roots.append(out / name)
    return roots


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--team", type=Path, default=None, help="a CHORUS team directory")
    parser.add_argument("--recording", type=Path, nargs="*", default=[], help="LeRobot dataset directories")
    parser.add_argument("--record", type=Path, default=None, help="record two robots with LeRobot here first")
    parser.add_argument("--horizon", type=int, default=50, help="action chunk length to compare (CHORUS trains 50)")
    parser.add_argument("--video-backend", default="pyav", help="LeRobot's decoder: pyav or torchcodec")
    args = parser.parse_args()

    datasets: list[tuple[Path, str]] = [(p, p.name) for p in args.recording]
    if args.record is not None:
        datasets += [(p, p.name) for p in record_with_lerobot(args.record)]
    if args.team is not None or not datasets:
        from chorus.data.synthetic import write_synthetic_team
        from chorus.data.team import TeamDataset

        team_root = args.team or write_synthetic_team(
            Path(tempfile.mkdtemp()) / "team", episodes=3, seconds=1.0, image_size=32
        )
        datasets += [(r.dataset.root, r.name) for r in TeamDataset(team_root).robots]
    diff = Differences()
    for root, name in datasets:
        check_dataset(root, name, horizon=args.horizon, video_backend=args.video_backend, diff=diff)
    print(f"{len(datasets)} datasets, {diff.count} differences")
    return 1 if diff.count else 0


if __name__ == "__main__":
    sys.exit(main())
