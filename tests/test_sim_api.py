"""The simulated team's API: per-robot isolation, non-blocking commands, bad input, determinism, the
lockstep ParallelEnv wrapper, the controller's accuracy."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from chorus.embodiments import get_embodiment
from chorus.errors import ChorusError
from chorus.sim.env import TeamParallelEnv
from chorus.sim.robots import euler_to_mat, mat_to_euler
from chorus.sim.tasks import TaskConfig, get_task
from chorus.sim.tasks.base import sim_spec
from chorus.sim.team import SimTeam, tick_schedule
from chorus.sim.world import ActionCodec

SMALL = TaskConfig((32, 32))


@pytest.fixture
def team():
    t = SimTeam(get_task("handover", SMALL), seed=1)
    yield t
    t.close()


def test_observation_is_the_robots_own(team: SimTeam) -> None:
    yam, kin = team.handles["yam"], team.handles["kinova"]
    o_yam, o_kin = yam.observe(), kin.observe()
    assert o_yam["state"].shape == (10,) and o_kin["state"].shape == (11,)
    assert set(o_yam["images"]) == {"top", "wrist"}
    assert not np.array_equal(o_yam["images"]["top"], o_kin["images"]["top"])  # its own camera
    # Moving only the Kinova changes only the Kinova's state.
    target = o_kin["state"].copy()
    target[3] += 0.08  # end effector 8 cm further forward
    kin.act(target)
    team.advance_to(1.5)
    yam_after, kin_after = yam.observe()["state"], kin.observe()["state"]
    np.testing.assert_allclose(yam_after, o_yam["state"], atol=2e-3)
    assert abs(kin_after[3] - target[3]) < 0.01


def test_act_is_non_blocking_and_held(team: SimTeam) -> None:
    kin = team.handles["kinova"]
    t0 = team.time
    a = kin.observe()["state"].copy()
    a[0] = 0.2  # drive the base 20 cm forward
    kin.act(a)
    assert team.time == t0  # act() returned without advancing the simulation
    team.advance_to(t0 + 2.0)
    assert abs(kin.observe()["state"][0] - 0.2) < 0.02  # the command was held the whole time


def test_bad_actions_are_one_line_errors_and_disturb_nobody(team: SimTeam) -> None:
    yam, kin = team.handles["yam"], team.handles["kinova"]
    good = kin.observe()["state"].copy()
    good[3] += 0.05
    kin.act(good)
    before = team.world.current_action("kinova").copy()
    with pytest.raises(ChorusError, match=r"action has shape \(3,\)"):
        kin.act(np.zeros(3))
    bad = good.copy()
    bad[2] = np.nan
    with pytest.raises(ChorusError, match="NaN"):
        kin.act(bad)
    np.testing.assert_allclose(team.world.current_action("kinova"), before)  # the last good command stands
    yam.act(yam.observe()["state"])  # the teammate's handle still works
    team.advance_to(0.5)


def test_actions_are_clipped_to_the_embodiments_limits(team: SimTeam) -> None:
    kin = team.handles["kinova"]
    a = kin.observe()["state"].copy()
    a[10] = 7.0  # gripper beyond 1
    kin.act(a)
    assert team.world.current_action("kinova")[10] == pytest.approx(1.0)


def test_bad_names_and_resolutions() -> None:
    with pytest.raises(ChorusError, match="did you mean 'handover'"):
        get_task("handovr")
    with pytest.raises(ChorusError, match=r"robotron"):
        sim_spec("robotron/mobile")
    t = SimTeam(get_task("basket_lift", SMALL), seed=0)
    try:
        with pytest.raises(ChorusError, match="renderer"):
            t.world.render("arx/top", 4, 4)
        with pytest.raises(ChorusError, match="renderer"):
            t.world.render("arx/top", 2048, 2048)
    finally:
        t.close()


def test_deterministic_under_a_seed() -> None:
    def states(seed: int) -> np.ndarray:
        t = SimTeam(get_task("basket_lift", SMALL), seed=seed)
        try:
            ops = t.task.operators(t.world, t.rng)
            for k in range(20):
                time = k / 10
                t.advance_to(time)
                for n in ("arx", "kinova"):
                    t.handles[n].act(ops[n].action(time))
            return np.concatenate([t.handles[n].observe()["state"] for n in ("arx", "kinova")])
        finally:
            t.close()

    a, b, c = states(3), states(3), states(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_tick_schedule_merges_each_robots_rate() -> None:
    sched = tick_schedule({"yam": 30.0, "kinova": 15.0}, 0.2)
    times = [t for t, _ in sched]
    assert len(times) == 6 and times[1] == pytest.approx(1 / 30)
    assert sched[0][1] == ["yam", "kinova"] and sched[1][1] == ["yam"]


def test_parallel_env_lockstep() -> None:
    env = TeamParallelEnv("handover", image_hw=(32, 32))
    obs, infos = env.reset(seed=0)
    assert env.agents == ["yam", "kinova"]
    for a in env.agents:
        assert env.observation_space(a)["state"].contains(obs[a]["state"])
        assert env.observation_space(a)["images"]["top"].contains(obs[a]["images"]["top"])
    acting_kinova = []
    for _ in range(6):
        actions = {a: obs[a]["state"] for a in env.agents}
        obs, rewards, _term, trunc, infos = env.step(actions)
        acting_kinova.append(infos["kinova"]["acting"])
        assert rewards == {"yam": 0.0, "kinova": 0.0} and not any(trunc.values())
    assert acting_kinova == [False, True, False, True, False, True]  # 15 Hz inside a 30 Hz step
    with pytest.raises(ChorusError, match="unknown agents"):
        env.step({"ur5": np.zeros(3)})
    env.close()


def test_codec_round_trips_both_rotation_layouts() -> None:
    rng = np.random.default_rng(0)
    for key in ("kinova/mobile", "yam/mobile"):
        codec = ActionCodec(get_embodiment(key))
        rot = euler_to_mat(rng.uniform(-1, 1, 3))
        a = codec.encode(np.array([0.1, -0.2, 0.3]), np.array([0.4, 0.0, -0.1]), rot, 0.7)
        _base, pos, rot2, grip = codec.decode(a, np.zeros(3))
        np.testing.assert_allclose(rot2, rot, atol=1e-9)
        assert grip == pytest.approx(0.7) and pos[0] == pytest.approx(0.4)
    np.testing.assert_allclose(mat_to_euler(euler_to_mat(np.array([0.2, -0.4, 1.0]))), [0.2, -0.4, 1.0])


def test_controller_reaches_commanded_poses(team: SimTeam) -> None:
    """The end effector tracks an absolute pose target in the robot's own frame within 5 mm."""
    kin = team.handles["kinova"]
    start = kin.observe()["state"].copy()
    for dx, dy, dz in ((0.05, 0.05, 0.05), (0.1, -0.08, -0.02)):
        a = start.copy()
        a[3:6] += (dx, dy, dz)
        kin.act(a)
        team.advance_to(team.time + 2.0)
        np.testing.assert_allclose(kin.observe()["state"][3:6], a[3:6], atol=5e-3)


def test_handles_can_be_driven_from_their_own_threads(team: SimTeam) -> None:
    """Each robot's loop in its own thread, observing and acting at its own rate, while the clock advances."""
    import threading

    errors: list[BaseException] = []
    counts = {"yam": 0, "kinova": 0}
    stop = threading.Event()

    def loop(name: str) -> None:
        h = team.handles[name]
        try:
            while not stop.is_set():
                obs = h.observe()
                h.act(obs["state"])
                counts[name] += 1
        except BaseException as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=loop, args=(n,)) for n in counts]
    for th in threads:
        th.start()
    for k in range(1, 16):
        team.advance_to(k / 30)
    stop.set()
    for th in threads:
        th.join(timeout=10)
    assert not errors and all(c > 0 for c in counts.values())
    assert team.time == pytest.approx(0.5)


def test_cameras_are_part_of_the_embodiment() -> None:
    """A robot carries the views its spec names (top only, or a rear view); an unknown one is refused."""
    import dataclasses

    from chorus.embodiments import Camera
    from chorus.sim.world import RobotPlacement, SimWorld, scene_xml

    spec = sim_spec("yam/mobile", image_hw=(32, 32), cameras=("top", "rear"))
    robots = [RobotPlacement("yam", "yam", spec, (0.0, -0.5), np.pi / 2)]
    world = SimWorld(scene_xml("", robots), robots)
    try:
        world.settle()
        top, rear = world.render("yam/top", 32, 32), world.render("yam/rear", 32, 32)
        assert top.shape == rear.shape == (32, 32, 3) and not np.array_equal(top, rear)
    finally:
        world.close()
    bad = dataclasses.replace(spec, cameras=(Camera("belly", 32, 32),))
    robots = [RobotPlacement("yam", "yam", bad, (0.0, -0.5), 0.0)]
    with pytest.raises(ChorusError, match=r"cameras \['belly'\] the simulator does not mount"):
        SimWorld(scene_xml("", robots), robots)


def test_collisions_between_robots_and_with_static_geoms() -> None:
    """Detected geometrically: the ARX driven into the desk, two robots placed on top of each other."""
    from chorus.sim.world import RobotPlacement, SimWorld, scene_xml

    team = SimTeam(get_task("basket_lift", SMALL), seed=0)
    try:
        assert team.collisions(static=("table",)) == []
        a = team.handles["arx"].observe()["state"].copy()
        a[0] = 0.3  # drive 30 cm forward: the chassis into the desk
        team.handles["arx"].act(a)
        team.advance_to(3.0)
        assert ("arx", "table") in team.collisions(static=("table",))
        assert ("arx", "kinova") not in team.collisions()
        with pytest.raises(ChorusError, match="no geoms named"):
            team.collisions(static=("door_frame",))
    finally:
        team.close()
    spec = sim_spec("yam/mobile", image_hw=(32, 32))
    robots = [RobotPlacement("a", "yam", spec, (0.0, 0.0), 0.0), RobotPlacement("b", "yam", spec, (0.1, 0.0), 0.0)]
    world = SimWorld(scene_xml("", robots), robots)
    try:
        world.settle()
        assert world.collisions() == [("a", "b")]
    finally:
        world.close()


def _pixels_of(team: SimTeam, camera: str, geom: str) -> int:
    seg = team.world.render(camera, 64, 64, segmentation=True)
    gid = team.world.geom_id(geom)
    return int(((seg[..., 0] == gid) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))).sum())


@pytest.mark.parametrize(("task", "geom"), [("tape_measure", "tape_case"), ("handover", "book")])
def test_the_yams_head_camera_sees_the_object_at_the_start(task: str, geom: str) -> None:
    # On the mast behind the shoulder the YAM's arm at rest hid the object (1-6 px of the case);
    # beside the arm, aimed across the desk at the teammate, the case is 28-33 px at 64 px (a patch has
    # 256), anywhere in its region: something the vision tower can find.
    counts = []
    for seed in range(4):
        team = SimTeam(get_task(task), seed=seed)
        try:
            counts.append(_pixels_of(team, "yam/top", geom))
        finally:
            team.close()
    assert min(counts) >= 25, counts


def test_held_names_what_both_fingers_touch_whatever_the_task_meant() -> None:
    """A scripted tape episode: nothing is held before the robots close; the YAM's fingers end on the case,
    the Kinova's on the tab it pulled out; a robot's own geoms never count."""
    from chorus.sim.team import run_episode, scripted_controllers

    team = SimTeam(get_task("tape_measure", TaskConfig((16, 16))), seed=0)
    start: dict[str, list[str]] = {}

    def on_tick(t: float, tm: SimTeam) -> None:
        if not start:
            start.update({r: tm.world.held(r) for r in ("yam", "kinova")})

    try:
        res = run_episode(team, scripted_controllers(team), on_tick=on_tick)
        w = team.world
        assert res.score == 1.0
        assert start == {"yam": [], "kinova": []}
        assert w.held("yam") == ["tape_case"] and w.held("kinova") == ["tape_tab"]
        own = {mujoco.mj_id2name(w.model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in w.robot_geoms("kinova")}
        assert not own & set(w.held("kinova"))
    finally:
        team.close()
