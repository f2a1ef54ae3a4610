"""The maze's pointgoal control: the goal's distance and bearing in the state vector (Habitat
PointNav's GPS+compass), in the env, the collected data, the checkpoint and the evaluation env."""

import dataclasses
import math

import jax
import numpy as np
import pytest

from dm_jax.agent import Agent
from dm_jax.checkpoint import load_params
from dm_jax.data import DatasetWriter, EpisodeDataset, dataset_state_sensors
from dm_jax.data.synthetic import episode_seed, make_episode
from envs.maze import MazeConfig, MazeEnv, motion
from envs.maze.collect import collect
from eval.habitat import env_config_for
from tests.train.test_feature_cache import tcfg
from train.loop import run


def bearing_of(proprio) -> float:
    return math.atan2(float(proprio[2]), float(proprio[1]))


def test_the_state_vector_is_the_goals_distance_and_bearing_and_nothing_else_changes():
    plain = MazeEnv.from_names(["Convoy"])
    sensed = MazeEnv.from_names(["Convoy"], MazeConfig(pointgoal=True))
    key = jax.random.PRNGKey(5)
    a, b = plain.reset(key, 0, 1), sensed.reset(key, 0, 1)
    assert not np.asarray(a.proprio).any()
    np.testing.assert_array_equal(a.obs, b.obs)
    delta = np.asarray(b.goal_pos - b.pos)
    assert float(b.proprio[0]) == pytest.approx(np.linalg.norm(delta), abs=1e-5)
    world = math.atan2(delta[1], delta[0])
    assert math.cos(bearing_of(b.proprio) - (world - float(b.yaw))) == pytest.approx(1.0, abs=1e-5)
    assert not np.asarray(b.proprio[3:]).any()

    # A left turn (counter-clockwise) moves the goal 30 degrees to the right; a step forward
    # brings a goal ahead closer; the frames stay those of the plain env.
    turned = sensed.step(b, motion.TURN_LEFT)
    diff = bearing_of(turned.proprio) - bearing_of(b.proprio)
    assert math.cos(diff + math.radians(30)) == pytest.approx(1.0, abs=1e-5)
    assert float(turned.proprio[0]) == pytest.approx(float(b.proprio[0]), abs=1e-5)
    np.testing.assert_array_equal(plain.step(a, motion.TURN_LEFT).obs, turned.obs)
    stopped = sensed.step(turned, motion.STOP)
    after = sensed.step(stopped, motion.MOVE_FORWARD)  # a done episode keeps its last state
    np.testing.assert_array_equal(after.proprio, stopped.proprio)


def test_collected_episodes_store_the_envs_state_vector_and_a_folder_keeps_one_kind(tmp_path):
    out = tmp_path / "pointgoal"
    collect(str(out), ("Convoy",), 2, seed=0, batch=4, difficulty="easy", pointgoal=True, progress=False)
    ds = EpisodeDataset(out)
    assert dataset_state_sensors(ds) == ("pointgoal",)
    for i in range(len(ds)):
        ep = ds.episode(i)
        assert ds.meta(i)["extra"]["pointgoal"] is True
        # the distance shrinks to within the expert's stop radius, the last step is its STOP
        assert ep.state[0, 0] > ep.state[-1, 0] and ep.state[-1, 0] < 1.0
        np.testing.assert_allclose(np.hypot(ep.state[:, 1], ep.state[:, 2]), 1.0, atol=1e-5)
        assert not ep.state[:, 3:].any()
    with pytest.raises(ValueError, match="with the pointgoal state vector"):
        collect(str(out), ("Convoy",), 3, seed=0, batch=4, difficulty="easy", progress=False)


def write_dataset(root, n: int, *, pointgoal: bool):
    with DatasetWriter(root) as w:
        for i in range(n):
            ep = make_episode(episode_seed(0, i), frame_size=64, max_len=10)
            extra = dict(ep.extra or {}, **({"pointgoal": True} if pointgoal else {}))
            w.append(dataclasses.replace(ep, domain="maze", prompt_text=None, extra=extra))
    return str(root)


def test_a_run_records_its_state_sensors_and_evaluation_builds_the_env_to_match(tmp_path):
    sensed = write_dataset(tmp_path / "sensed", 6, pointgoal=True)
    plain = write_dataset(tmp_path / "plain", 6, pointgoal=False)
    assert dataset_state_sensors(EpisodeDataset(plain)) == ()
    run(tcfg(tmp_path / "il", sensed, phase=2, variant="il_only", steps=1, ckpt_every=1))
    assert load_params(str(tmp_path / "il"))[2]["state_sensors"] == ["pointgoal"]
    assert env_config_for(Agent.load(str(tmp_path / "il"))).pointgoal
    assert not env_config_for(None).pointgoal
    with pytest.raises(ValueError, match="state vectors differ"):
        run(tcfg(tmp_path / "mixed", (sensed, plain), phase=2, variant="il_only", steps=1))
    with pytest.raises(ValueError, match="init-from .* no sensor"):  # fine-tuning across kinds
        run(tcfg(tmp_path / "across", plain, phase=2, variant="il_only", steps=1, init_from=str(tmp_path / "il")))
    # a checkpoint of data without the sensor acts in the plain env
    run(tcfg(tmp_path / "plain_il", plain, phase=2, variant="il_only", steps=1, ckpt_every=1))
    agent = Agent.load(str(tmp_path / "plain_il"))
    assert agent.meta["state_sensors"] == [] and not env_config_for(agent).pointgoal
    agent.meta["state_sensors"] = ["lidar"]
    with pytest.raises(ValueError, match="lidar"):
        env_config_for(agent)
    # the evaluation's table names what the policy was told of its goal
    from eval import habitat

    row = dict(policy="model", scene="overall", difficulty="overall", episodes=1)
    row.update({m: 0.0 for m in habitat.METRICS}, **{m + "_std": 0.0 for m in habitat.METRICS})
    for ckpt, sensors in (
        (tmp_path / "il", "goal image + pointgoal sensor"),
        (tmp_path / "plain_il", "goal image alone"),
    ):
        cfg = habitat.Config(checkpoint=str(ckpt), episodes=1, seeds=1)
        title = habitat.write(cfg, [row], 0.0, json_path=str(tmp_path / "e.json")).splitlines()[0]
        assert f"ImageNav (maze), {sensors}" in title, title
