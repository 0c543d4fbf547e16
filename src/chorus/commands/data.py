"""`chorus data info | validate | stats | team-create | synth | tour` and `chorus embodiments list | show`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from chorus.console import console
from chorus.console import progress as _progress
from chorus.console import table as _table
from chorus.errors import ChorusError


# ------------------------------------------------------------------------------------------------ data
@dataclass(frozen=True)
class DataInfo:
    """Show a team dataset: robots, rates, episodes, frames and sampling shares."""

    path: tyro.conf.Positional[Path]  # team directory (holds team.json)

    def run(self) -> None:
        from chorus.data.sampler import robot_shares
        from chorus.data.team import TeamDataset

        team = TeamDataset(self.path, check_videos=False)
        counts = {r.name: team.num_frames(r.name) for r in team.robots}
        uni, bal = robot_shares(counts, "uniform"), robot_shares(counts, "balanced")
        table = _table(
            f"team '{team.name}' — {team.num_episodes} episodes — task: {team.manifest.task}",
            "robot",
            "embodiment",
            "Hz",
            "frames",
            "seconds",
            "action dims",
            "cameras",
            "share uniform",
            "share balanced",
            "prompt",
        )
        for r in team.robots:
            cams = ", ".join(f"{c.name} {c.height}x{c.width}" for c in r.spec.cameras)
            table.add_row(
                r.name,
                r.spec.key,
                str(r.fps),
                str(counts[r.name]),
                f"{counts[r.name] / r.fps:.1f}",
                str(r.spec.action_dim),
                cams,
                f"{uni[r.name]:.1%}",
                f"{bal[r.name]:.1%}",
                r.prompt,
            )
        console.print(table)
        stats_path = self.path / "norm_stats.json"
        console.print(f"norm stats: {stats_path if stats_path.is_file() else 'missing (run `chorus data stats`)'}")
        for name, n in team.uncommitted_episodes().items():
            console.print(f"note: robot '{name}' holds {n} uncommitted trailing episode(s); they are ignored")


@dataclass(frozen=True)
class DataValidate:
    """Check a team dataset end to end (manifest, metadata, numeric data, every camera stream decoded)."""

    path: tyro.conf.Positional[Path]  # team directory
    decode_videos: bool = True  # decode every camera stream (slower, catches truncated files)

    def run(self) -> None:
        from chorus.data.validate import validate_team

        with _progress() as bar:
            task = bar.add_task("decoding camera streams", total=None)
            report = validate_team(
                self.path,
                decode_videos=self.decode_videos,
                progress=lambda i, n: bar.update(task, completed=i, total=n),
            )
        for note in report.notes:
            console.print(f"note: {note}")
        parts = ", ".join(
            f"{k}: {v['episodes']} episodes / {v['frames']} frames at {v['fps']} Hz" for k, v in report.robots.items()
        )
        console.print(f"ok: team '{report.team}' is valid ({parts})")


@dataclass(frozen=True)
class DataStats:
    """Compute per-robot normalisation stats and write them to <dir>/norm_stats.json (team or corpus)."""

    path: tyro.conf.Positional[Path]  # team directory or single-robot corpus directory
    out: Path | None = None  # where to write; default <dir>/norm_stats.json

    def run(self) -> None:
        from chorus.data.corpus import open_source
        from chorus.data.stats import NORM_STATS_NAME, compute_team_stats, save_stats

        team = open_source(self.path)
        with _progress() as bar:
            task = bar.add_task("computing norm stats", total=sum(team.num_frames(r.name) for r in team.robots))
            stats = compute_team_stats(team, progress=lambda _name, n: bar.advance(task, n))
        out = self.out or self.path / NORM_STATS_NAME
        save_stats(out, stats)
        table = _table(f"norm stats -> {out}", "robot", "quantity", "dims", "frames", "constant dims (not scaled)")
        from chorus.transforms import constant_dims

        for name, s in stats.items():
            spec = team.robot(name).spec
            for q, a, names in (("state", s.state, spec.state_names), ("action", s.action, spec.action_names)):
                const = [n for n, c in zip(names, constant_dims(a), strict=True) if c]
                table.add_row(name, q, str(a.dim), str(a.count), ", ".join(const) or "-")
        console.print(table)


@dataclass(frozen=True)
class DataTeamCreate:
    """Make a team from existing per-robot LeRobot v3.0 datasets described by a JSON spec (see docs/data.md)."""

    spec: tyro.conf.Positional[Path]  # JSON: team, task, robots (name, embodiment, role, dataset), start_times
    out: Path  # new team directory
    link: bool = False  # reference the datasets where they are instead of copying them

    def run(self) -> None:
        from chorus.data.importer import create_team

        out = create_team(self.spec, self.out, link=self.link)
        console.print(f"ok: team written to {out}; next: `chorus data stats {out}`")


@dataclass(frozen=True)
class DataSynth:
    """Write a toy team dataset (robots at different rates lifting an object together)."""

    out: tyro.conf.Positional[Path]  # new team directory
    episodes: int = 8  # team episodes
    seconds: float = 4.0  # episode length
    image_size: int = 64  # camera resolution (square)
    seed: int = 0

    def run(self) -> None:
        from chorus.data.synthetic import write_synthetic_team

        if self.out.exists():
            raise ChorusError(f"{self.out}: already exists; choose a new output directory")
        with _progress() as bar:
            bar.add_task("recording toy team episodes", total=None)
            write_synthetic_team(
                self.out, episodes=self.episodes, seconds=self.seconds, image_size=self.image_size, seed=self.seed
            )
        console.print(f"ok: toy team written to {self.out}")


@dataclass(frozen=True)
class DataTour:
    """The data layer end to end on a toy team: record, check, stats, per-robot tuples through the robot
    sampler, the centralized view, pictures of a batch and of the streams' timeline."""

    out: Path = Path("outputs/data_tour")  # output directory (recreated if it holds an earlier tour)
    episodes: int = 8  # team episodes to record
    batch_size: int = 32
    num_workers: int = 2  # DataLoader worker processes

    def run(self) -> None:
        from chorus.data.tour import run_tour

        run_tour(
            self.out, episodes=self.episodes, batch_size=self.batch_size, num_workers=self.num_workers, console=console
        )


DataCommand = (
    Annotated[DataInfo, tyro.conf.subcommand("info")]
    | Annotated[DataValidate, tyro.conf.subcommand("validate")]
    | Annotated[DataStats, tyro.conf.subcommand("stats")]
    | Annotated[DataTeamCreate, tyro.conf.subcommand("team-create")]
    | Annotated[DataSynth, tyro.conf.subcommand("synth")]
    | Annotated[DataTour, tyro.conf.subcommand("tour")]
)


@dataclass(frozen=True)
class Data:
    """Team datasets: info, validate, stats, team-create, synth."""

    cmd: DataCommand

    def run(self) -> None:
        self.cmd.run()


# ----------------------------------------------------------------------------------------- embodiments
@dataclass(frozen=True)
class EmbodimentsList:
    """List registered embodiments."""

    def run(self) -> None:
        from chorus.embodiments import list_embodiments

        table = _table("embodiments", "key", "token", "Hz", "action", "state", "cameras", "description")
        for s in list_embodiments():
            table.add_row(
                s.key,
                s.token,
                f"{s.control_hz:g}",
                str(s.action_dim),
                str(s.state_dim),
                ", ".join(s.camera_names),
                s.description,
            )
        console.print(table)


@dataclass(frozen=True)
class EmbodimentsShow:
    """Show one embodiment's action layout and limits."""

    key: tyro.conf.Positional[str]  # name or name/variant

    def run(self) -> None:
        from chorus.embodiments import get_embodiment

        s = get_embodiment(self.key)
        table = _table(
            f"{s.key} {s.token} {s.control_hz:g} Hz — {s.description}",
            "#",
            "action dim",
            "group",
            "low",
            "high",
            "unit",
            "representation",
        )
        for i, d in enumerate(s.action):
            table.add_row(str(i), d.name, d.group, f"{d.low:g}", f"{d.high:g}", d.unit, d.representation)
        console.print(table)
        console.print(
            "cameras: " + ", ".join(f"{c.name} ({c.height}x{c.width}, slot {c.slot_name})" for c in s.cameras)
        )


EmbodimentsCommand = (
    Annotated[EmbodimentsList, tyro.conf.subcommand("list")] | Annotated[EmbodimentsShow, tyro.conf.subcommand("show")]
)


@dataclass(frozen=True)
class Embodiments:
    """Registered robots: list, show."""

    cmd: EmbodimentsCommand

    def run(self) -> None:
        self.cmd.run()
