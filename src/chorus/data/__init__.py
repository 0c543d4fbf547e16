"""The multi-robot data layer: team datasets on disk -> per-robot tuples -> robot-sampled batches.

Typical use (after `chorus data stats teams/handover`)::

    from chorus.data import TeamDataset, TeamTupleDataset, TupleConfig, make_dataloader
    team = TeamDataset("teams/handover")
    loader = make_dataloader(TeamTupleDataset(team, config=TupleConfig(horizon=50)), batch_size=64)
"""

from chorus.data.centralized import CentralizedConfig, CentralizedTeamDataset
from chorus.data.manifest import TeamManifest, load_manifest
from chorus.data.sampler import RobotSampler, make_dataloader, robot_shares
from chorus.data.stats import ArrayStats, RobotStats, compute_team_stats, load_stats, save_stats
from chorus.data.team import TeamDataset, TeamRobot, TeamWriter
from chorus.data.tuples import TeamTupleDataset, TupleConfig, split_episodes

__all__ = [
    "ArrayStats",
    "CentralizedConfig",
    "CentralizedTeamDataset",
    "RobotSampler",
    "RobotStats",
    "TeamDataset",
    "TeamManifest",
    "TeamRobot",
    "TeamTupleDataset",
    "TeamWriter",
    "TupleConfig",
    "compute_team_stats",
    "load_manifest",
    "load_stats",
    "make_dataloader",
    "robot_shares",
    "save_stats",
    "split_episodes",
]
