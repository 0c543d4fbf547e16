"""The centralized VLA baseline (paper Q3, Appendix C): one policy conditioned on every robot's cameras
and state at once, predicting the joint team action at one shared rate (the slowest robot's,
``downsample``, or the fastest's, ``upsample``). Trained with CHORUS's recipe on the same base, from a
one-robot "team" dataset (:mod:`chorus.baselines.centralized.data`); deployed by a runtime that gathers
all observations for each query (``chorus.runtime.rollout.run_rollout(..., centralized=True)``)."""

from chorus.baselines.centralized.data import TEAM_ROBOT, joint_spec, write_centralized_team
from chorus.baselines.centralized.train import centralized_data, train_centralized

__all__ = ["TEAM_ROBOT", "centralized_data", "joint_spec", "train_centralized", "write_centralized_team"]
