"""Reach noise in scripted demonstrations (DART-style): the hand is sent off the operator's path while it
reaches, the operator's own command is what gets recorded, and nothing else of the episode changes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chorus.data.team import TeamDataset
from chorus.sim.collect import collect
from chorus.sim.demonstrators import Demonstrators
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.team import SimTeam, run_episode, scripted_controllers

NOISE = 0.015
EE = slice(3, 6)  # ee_x, ee_y, ee_z in both handover robots' action layouts


def episode(noise: float, seed: int = 0):
    """A recorded handover episode, and per robot and tick the command the hand was sent."""
    team = SimTeam(get_task("handover", TaskConfig((16, 16))), seed=seed)
    sent: dict[str, list[np.ndarray]] = {n: [] for n in team.handles}
    ctl = scripted_controllers(team, Demonstrators(reach_noise=noise))

    def watch(name: str):
        inner = ctl[name]

        def act(t: float, obs: dict) -> np.ndarray:
            a = inner(t, obs)
            sent[name].append(team.world.as_recorded(name, a))
            return a

        act.privileged, act.label = True, inner.label  # type: ignore[attr-defined]
        return act

    try:
        res = run_episode(team, {n: watch(n) for n in ctl}, record=True)
        return res, {n: np.array(v) for n, v in sent.items()}, team.task.present_dx
    finally:
        team.close()


@pytest.fixture(scope="module")
def runs():
    return {noise: episode(noise) for noise in (0.0, NOISE)}


def test_no_reach_noise_sends_the_recorded_command(runs) -> None:
    res, sent, _ = runs[0.0]
    assert res.score == 1.0
    for name, rec in res.recordings.items():
        np.testing.assert_array_equal(np.array(rec.actions), sent[name].astype(np.float32))


def test_reach_noise_sends_the_hand_off_the_recorded_command_only_while_reaching(runs) -> None:
    res, sent, _ = runs[NOISE]
    assert res.score == 1.0  # the script still succeeds: the offset fades before each arrival it checks
    for name, rec in res.recordings.items():
        recorded = np.array(rec.actions)
        gap = np.linalg.norm(sent[name][:, EE] - recorded[:, EE], axis=1)  # (T,) m
        off = gap > 1e-5
        assert 0.01 < gap.max() < 6 * NOISE, name  # cm-scale, bounded by the noise's size
        assert 0.05 < off.mean() < 0.6, name  # part of the episode, not all of it
        # everything but the hand's position is the operator's own command
        np.testing.assert_allclose(np.delete(sent[name], EE, axis=1), np.delete(recorded, EE, axis=1), atol=1e-6)
        # the last ticks (after the handover) are noise-free
        assert not off[-10:].any(), name
    # the Kinova is off its path only before it closes on the book (its reach), never while holding
    kin = np.array(res.recordings["kinova"].actions)
    gap = np.linalg.norm(sent["kinova"][:, EE] - kin[:, EE], axis=1)
    closed = np.nonzero(kin[:, -1] > 0.5)[0][0]
    assert gap[:closed].max() > 0.01 and gap[closed:].max() < 1e-5  # float32 recording


def test_the_hand_goes_where_it_was_sent_and_the_scene_stays_the_seeds(runs) -> None:
    clean, _, dx0 = runs[0.0]
    noisy, sent, dx1 = runs[NOISE]
    assert dx0 == dx1  # the scene's own draws are untouched: the noise has its own generator
    st0 = np.array(clean.recordings["kinova"].states)
    st1 = np.array(noisy.recordings["kinova"].states)
    n = min(len(st0), len(st1))
    assert np.abs(st1[:n, EE] - st0[:n, EE]).max() > 0.01  # the measured hand moved off the clean run's
    # and it tracks the command it was sent: two ticks on, the hand is off its recorded command the way
    # the sent one was (per axis correlation over the ticks it was sent elsewhere)
    for name, rec in noisy.recordings.items():
        own, state = np.array(rec.actions)[:, EE], np.array(rec.states)[:, EE]
        shift = sent[name][:, EE] - own
        k = np.nonzero(np.linalg.norm(shift, axis=1) > 1e-5)[0]
        k = k[k + 2 < len(own)]
        lag = state[k + 2] - own[k + 2]
        r = [np.corrcoef(lag[:, a], shift[k, a])[0, 1] for a in range(3)]
        assert min(r) > 0.4 and np.mean(r) > 0.6, (name, r)


def test_reach_noise_is_reproducible() -> None:
    a, _, _ = episode(NOISE, seed=1)
    b, _, _ = episode(NOISE, seed=1)
    for name in a.recordings:
        np.testing.assert_array_equal(np.array(a.recordings[name].actions), np.array(b.recordings[name].actions))
        np.testing.assert_array_equal(np.array(a.recordings[name].states), np.array(b.recordings[name].states))


def test_collect_records_the_operators_command_with_reach_noise(tmp_path: Path) -> None:
    collect("handover", 1, tmp_path / "clean", image_hw=(16, 16))
    collect("handover", 1, tmp_path / "noisy", image_hw=(16, 16), demonstrators=Demonstrators(reach_noise=NOISE))
    clean, noisy = (TeamDataset(tmp_path / d).robot("kinova").dataset.episode(0) for d in ("clean", "noisy"))
    n = min(clean.length, noisy.length)
    assert np.abs(noisy.state[:n, EE] - clean.state[:n, EE]).max() > 0.01  # the reach went elsewhere
    np.testing.assert_array_equal(noisy.state[:5], clean.state[:5])  # before any reach, the same episode
    res, _, _ = episode(NOISE)  # and the dataset holds the recorded (own) commands of that episode
    own = np.array(res.recordings["kinova"].actions)[: noisy.length]
    np.testing.assert_allclose(noisy.action, own, atol=1e-6)
