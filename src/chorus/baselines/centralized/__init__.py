"""The centralized VLA baseline (paper Q3, Appendix C): one policy conditioned on every robot's cameras
and state at once, predicting the joint team action at one shared rate (the slowest robot's,
``downsample``, or the fastest's, ``upsample``). Trained with CHORUS's recipe on the same base, from a
one-robot "team" dataset (:mod:`chorus.baselines.centralized.data`); deployed with one controller that
gathers every robot's observation for each query and splits the joint answer
(:mod:`chorus.baselines.centralized.deploy`)."""

from chorus.baselines.centralized.data import TEAM_ROBOT, joint_spec, write_centralized_team
from chorus.baselines.centralized.deploy import CENTRALIZED, Centralized
from chorus.baselines.centralized.train import centralized_data, train_centralized

__all__ = [
    "CENTRALIZED",
    "TEAM_ROBOT",
    "Centralized",
    "centralized_data",
    "joint_spec",
    "train_centralized",
    "write_centralized_team",
]
