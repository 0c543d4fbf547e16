"""How the scripted demonstrators vary while they record, beyond what every demonstration has: one settings
object (``Demonstrators``) for ``chorus sim collect`` and the experiment harness, light to import."""

from __future__ import annotations

from dataclasses import dataclass

from chorus.errors import ChorusError

#: the most a demonstration's hand may be sent off its path while reaching (m, std per axis): beyond it the
#: noise sweeps through objects a hand reaches for, and a script's grasp is no longer what is demonstrated
MAX_REACH_NOISE = 0.05
#: the most a demonstration's wrist may wander (rad per axis): beyond it the fingers move by more than a
#: book's or a handle's margin at the grasp
MAX_WRIST_WANDER = 0.1


def _in_range(value: float, most: float, what: str, unit: str, meaning: str) -> float:
    """``value`` as a float where it is in [0, ``most``] (NaN is not); else a ChorusError saying what it means."""
    if not 0.0 <= value <= most:
        raise ChorusError(f"{what} {value} {unit}: give 0 (none) up to {most} {unit}, {meaning}")
    return float(value)


def check_reach_noise(std: float) -> float:
    return _in_range(std, MAX_REACH_NOISE, "reach noise", "m", "the std per axis of the offset the hand is sent "
                     "off its operator's path while reaching (about a policy's own reach error, 1-2 cm)")  # fmt: skip


def check_wrist_wander(amplitude: float) -> float:
    return _in_range(amplitude, MAX_WRIST_WANDER, "wrist wander", "rad", "the largest angle per axis the "
                     "operators' wrists turn off their command (a person's: 0.01-0.03)")  # fmt: skip


def check_retry_share(share: float) -> float:
    return _in_range(share, 1.0, "retry share", "", "the share of episodes whose first grasp closes on air and "
                     "is tried again")  # fmt: skip


@dataclass(frozen=True)
class Demonstrators:
    """How the scripted operators vary while they record, beyond what every demonstration has (each off by
    default: the protocol's demonstrations). Each draws from a generator of its own, so an episode's scene
    and every other draw stay those of the same seed without it (``chorus.sim.team.scripted_controllers``)."""

    #: m, std per axis: DART-style noise injection while reaching: each hand is sent off its operator's
    #: path by a slowly varying offset and the operator's own command is recorded, so the demonstrations
    #: show the way back from a policy's own reach error (0: none; docs/sim.md)
    reach_noise: float = 0.0
    #: rad, the largest angle per axis: each operator's commanded wrist orientation wanders by slow sines,
    #: as a person's does, so that "the wrist exactly as commanded" cannot mark a grasp's hold (0: none)
    wrist_wander: float = 0.0
    #: the share of episodes in which a demonstrator that can retry (the task's ``retries``: handover's
    #: Kinova, tape_measure's YAM and Kinova, each drawn apart) closes its first grasp on air, feels the
    #: empty grip, opens and grasps again (0: none)
    retry_share: float = 0.0

    def check(self) -> Demonstrators:
        """Itself, where every value is in range; else a ChorusError saying what the value means."""
        check_reach_noise(self.reach_noise)
        check_wrist_wander(self.wrist_wander)
        check_retry_share(self.retry_share)
        return self

    def check_for(self, task: object) -> Demonstrators:
        """``check``, and that ``task`` (a ``chorus.sim.tasks.base.Task``) has a demonstrator that can retry
        where a retry share is asked for."""
        self.check()
        if self.retry_share > 0 and not getattr(task, "retries", ()):
            raise ChorusError(f"task '{getattr(task, 'name', task)}': no demonstrator of it can miss a grasp and "
                              "retry; collect it without a retry share (handover's Kinova and tape_measure's "
                              "YAM and Kinova can)")  # fmt: skip
        return self

    def key(self) -> dict[str, float]:
        """The values in use (non-zero), for a model's key: data recorded without any keeps its key."""
        return {k: v for k, v in vars(self).items() if v > 0}

    def suffix(self) -> str:
        """A dataset directory's suffix naming the values in use ("" for the protocol's demonstrations)."""
        short = {"reach_noise": "noise", "wrist_wander": "wander", "retry_share": "retry"}
        return "".join(f"-{short[k]}{v:g}" for k, v in self.key().items())
