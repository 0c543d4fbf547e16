"""Bring existing per-robot LeRobot v3.0 recordings together as a team (`chorus data team-create`).

The input is a small JSON file::

    {
      "team": "tidybot_handover",
      "task": "hand the book over",
      "robots": [
        {"name": "yam", "embodiment": "yam/arm", "role": "You hold the book out.", "dataset": "/data/yam"},
        {"name": "kinova", "embodiment": "kinova/mobile", "role": "You take the book.", "dataset": "/data/kinova",
         "cameras": {"top": "head", "wrist": "wrist"}}
      ],
      "start_times": [{"yam": 0.0, "kinova": 0.04}, ...]
    }

``cameras`` maps the embodiment's camera names to the dataset's (``observation.images.<name>``) when they
differ; ``start_times`` (optional, default 0) gives each team episode's stream starts on a shared clock;
an embodiment that is not registered can be given inline as ``"spec": {...}`` (EmbodimentSpec.to_json).
Everything is checked before anything is written, and the team appears at ``out`` only when complete.
"""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path
from typing import Any

from chorus.data.lerobot_v3 import INFO_PATH, STAGING_DIR, LeRobotV3Dataset, read_json
from chorus.data.manifest import RobotEntry, TeamEpisodeEntry, TeamManifest
from chorus.data.team import ROBOTS_DIR, TeamDataset, check_robot
from chorus.embodiments import Camera, resolve_embodiment
from chorus.errors import ChorusError, DataError


def create_team(spec_path: str | Path, out: str | Path, *, link: bool = False) -> Path:
    """Check the recordings named in ``spec_path`` and write the team to ``out`` (copied, or linked)."""
    spec_path, out = Path(spec_path), Path(out)
    obj = read_json(spec_path, "team spec")
    if out.exists():
        raise DataError(out, None, "already exists; choose a new output directory")
    for key in ("team", "task", "robots"):
        if key not in obj:
            raise DataError(spec_path, key, "required field is missing")
    if not obj["robots"]:
        raise DataError(spec_path, "robots", "a team needs at least one robot")
    entries: list[RobotEntry] = []
    datasets: list[LeRobotV3Dataset] = []
    for i, r in enumerate(obj["robots"]):
        for key in ("name", "embodiment", "role", "dataset"):
            if key not in r:
                raise DataError(spec_path, f"robots[{i}].{key}", "required field is missing")
        try:
            spec = resolve_embodiment(r["embodiment"], r.get("spec"))
        except ChorusError as e:
            raise DataError(spec_path, f"robots[{i}].embodiment", str(e)) from None
        src = Path(r["dataset"]).expanduser()
        if not src.is_absolute():
            src = (spec_path.parent / src).resolve()
        if not src.is_dir():
            raise DataError(src, f"robots[{i}].dataset", "robot dataset is missing")
        ds = LeRobotV3Dataset(src)
        cam_map = dict(r.get("cameras") or {})
        # The recording's own camera resolutions are the truth; the registered spec only names the cameras.
        spec = spec.with_cameras(
            *(
                Camera(c.name, *ds.cameras[cam_map.get(c.name, c.name)], c.slot)
                if cam_map.get(c.name, c.name) in ds.cameras
                else c
                for c in spec.cameras
            )
        )
        fps = int(r.get("fps", ds.fps))
        if fps != ds.fps:
            raise DataError(src / INFO_PATH, "fps", f"is {ds.fps} but the team spec says {fps}")
        entry = RobotEntry(
            name=str(r["name"]),
            embodiment=spec.key,
            role=str(r["role"]),
            dataset=str(src) if link else f"{ROBOTS_DIR}/{r['name']}",
            fps=fps,
            spec=spec.to_json(),
            cameras=cam_map,
        )
        check_robot(entry, spec, ds, spec_path)
        entries.append(entry)
        datasets.append(ds)
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        raise DataError(spec_path, "robots", f"robot names repeat: {names}")
    counts = {e.name: ds.num_episodes for e, ds in zip(entries, datasets, strict=True)}
    if len(set(counts.values())) != 1:
        worst = min(counts, key=counts.get)
        raise DataError(
            datasets[names.index(worst)].root / INFO_PATH,
            "total_episodes",
            f"episode counts differ across robots {counts}; episode i of every robot must be the same team episode",
        )
    n = next(iter(counts.values()))
    starts = _start_times(obj, spec_path, names, n)
    manifest = TeamManifest(
        team=str(obj["team"]),
        task=str(obj["task"]),
        robots=tuple(entries),
        episodes=tuple(TeamEpisodeEntry(s) for s in starts),
    )
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        tmp.mkdir(parents=True)
        if not link:
            for e, ds in zip(entries, datasets, strict=True):
                shutil.copytree(ds.root, tmp / e.dataset, ignore=shutil.ignore_patterns(STAGING_DIR, "*.tmp"))
        manifest.save(tmp)
        TeamDataset(tmp)  # the result must open with every check
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _start_times(obj: dict[str, Any], spec_path: Path, names: list[str], n: int) -> list[dict[str, float]]:
    given = obj.get("start_times")
    if given is None:
        return [dict.fromkeys(names, 0.0) for _ in range(n)]
    if len(given) != n:
        raise DataError(spec_path, "start_times", f"has {len(given)} entries for {n} team episodes")
    out = []
    for i, st in enumerate(given):
        if set(st) != set(names):
            raise DataError(spec_path, f"start_times[{i}]", f"needs one start time per robot {names}")
        out.append({k: float(v) for k, v in st.items()})
    return out
