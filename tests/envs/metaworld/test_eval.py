"""eval.metaworld: the expert score, reference policies, the CLI and its errors."""

import json
import math

import numpy as np
import pytest

from eval import metaworld as E


def test_expert_return_is_the_best_window_mean():
    r = [1.0, 5.0, 3.0, 9.0, 0.0]
    assert E.expert_return(r, 2) == pytest.approx(6.0)      # (3 + 9) / 2
    assert E.expert_return(r, 3) == pytest.approx(17 / 3)   # (5 + 3 + 9) / 3
    assert E.expert_return(r, 100) == pytest.approx(3.6)    # fewer than W: the mean of all
    assert E.expert_return(r, 1) == 9.0
    with pytest.raises(ValueError):
        E.expert_return([], 5)
    assert E.expert_score(50.0, 100.0) == 0.5 and math.isnan(E.expert_score(1.0, 0.0))


def test_reference_policies_batched_over_seeds():
    rows = E.evaluate(["reach-v3"], [E.expert_policy(), E.random_policy()], range(3), log=lambda *a: None)
    by = {r["policy"]: r for r in rows}
    assert by["expert"]["sr"] == 1.0 and by["expert"]["expert_score"] == pytest.approx(1.0)
    assert by["random"]["sr"] == 0.0
    lengths = by["expert"]["per_seed"]["length"]
    assert all(0 < n < 500 for n in lengths)          # stopped at the first success
    assert by["random"]["per_seed"]["length"] == [500] * 3
    # seeds are upstream's variations: the same seed gives the same episode
    again = E.evaluate(["reach-v3"], [E.expert_policy()], [2], log=lambda *a: None)
    assert again[0]["per_seed"]["ret"][0] == pytest.approx(by["expert"]["per_seed"]["ret"][2], rel=1e-6)


def test_cli_writes_tables_and_rejects_bad_input(tmp_path, capsys):
    js, md = tmp_path / "r.json", tmp_path / "r.md"
    assert E.main(["--reference", "expert", "--tasks", "push", "--seeds", "2", "--json", str(js),
                   "--markdown", str(md)]) == 0
    out = json.loads(js.read_text())
    assert out["rows"][0]["task"] == "push-v3" and out["means"]["expert"]["sr"] == 1.0
    assert "| push-v3 |" in md.read_text()
    assert E.main(["--reference", "expert", "--tasks", "psh"]) == 2
    assert "unknown Meta-World task" in capsys.readouterr().err
    assert E.main(["--reference", "expert", "--tasks", "push", "--seeds", "51"]) == 2
    assert E.main(["--tasks", "push"]) == 2  # nothing to evaluate
    assert E.main(["--reference", "expert", "--tasks", "push", "--expert-data", str(tmp_path)]) == 2
    assert E.main(["--reference", "expert", "--tasks", "push", "--backend", "mjx", "--video", "x.gif"]) == 2


def test_video_of_expert_episodes(tmp_path):
    from PIL import Image

    gif = tmp_path / "ep.gif"
    assert E.main(["--reference", "expert", "--tasks", "reach", "--seeds", "2", "--video", str(gif)]) == 0
    im = Image.open(gif)
    assert im.size == (2 * 224, 224) and im.n_frames > 5   # two episodes side by side


def test_expert_score_from_collected_data(tmp_path):
    from envs.metaworld import collect

    data = str(tmp_path / "d")
    collect.collect(["reach-v3"], data, 3, obs="state", progress_bar=False, log=lambda *a: None)
    returns = E.expert_returns_from_data(data)["reach-v3"]
    assert len(returns) == 3
    rows = E.evaluate(["reach-v3"], [E.random_policy()], range(2), window=2,
                      expert_data=E.expert_returns_from_data(data), log=lambda *a: None)
    assert rows[0]["expert_return"] == pytest.approx(E.expert_return(returns, 2))
    assert rows[0]["expert_score"] == pytest.approx(rows[0]["ret"] / rows[0]["expert_return"])


def test_goal_hidden_zeroes_the_goal_for_the_model_only(monkeypatch, tmp_path):
    """--goal-hidden: the model's state input has zeros where the goal is; the env (and so
    the reference experts) still observe it. Collection stores hidden goals likewise."""
    import types

    import numpy as np

    from dm_jax import policy as policy_lib
    from envs.metaworld import collect
    from dm_jax.data import EpisodeDataset

    seen = []

    def fake_make_act(model, obj, domain, greedy):
        def act(params, ctx, inputs, prompt, rng):
            seen.append(np.asarray(inputs["state"]))
            return np.zeros((inputs["state"].shape[0], 4), np.float32), None, ctx
        return act

    monkeypatch.setattr(policy_lib, "make_act", fake_make_act)
    monkeypatch.setattr(policy_lib, "init_context", lambda model, n: None)
    model = types.SimpleNamespace(cfg=types.SimpleNamespace(uses_images=False))
    obj = types.SimpleNamespace(uses_prompt=False)
    for hidden in (False, True):
        seen.clear()
        E.run_tasks(["reach-v3"], E.model_policy(model, None, obj, None, goal_hidden=hidden), [0])
        goal = np.stack(seen)[:, :, 36:39]
        assert (np.abs(goal).max() == 0) == hidden
    data = str(tmp_path / "d")
    collect.collect(["reach-v3"], data, 1, obs="state", goal_hidden=True, progress_bar=False, log=lambda *a: None)
    ep = EpisodeDataset(data).episode(0)
    assert np.abs(ep.state[:, 36:39]).max() == 0 and np.abs(ep.state[:, :3]).max() > 0
    assert ep.extra["goal_hidden"] is True and ep.success[-1]


def test_run_tasks_episode_cap():
    out = E.run_tasks(["reach-v3", "push-v3"], E.random_policy(), range(2), max_steps=7)
    assert all(list(r["length"]) == [7, 7] for r in out.values())


def test_tasks_stepped_on_threads_give_the_same_episodes():
    """env_threads: the tasks' NativeEnvs reset and step side by side on threads; every
    episode (success, return, length) is the one a task-after-task loop gives."""
    names = ["reach-v3", "pick-place-v3", "door-open-v3"]
    one = E.run_tasks(names, E.expert_policy(), range(2), env_threads=1, max_steps=60)
    three = E.run_tasks(names, E.expert_policy(), range(2), env_threads=3, max_steps=60)
    assert one.keys() == three.keys()
    for name in names:
        for k in ("success", "ret", "length"):
            np.testing.assert_array_equal(one[name][k], three[name][k])
    assert one["reach-v3"]["success"].all()   # an episode that ends early is among them


def test_run_tasks_wall_time_breakdown():
    """timings says where the wall time went: the parts add up to the call, the loop counts
    its steps, and a policy that sleeps shows up under policy (the benchmark's breakdown)."""
    import time

    slow = E.random_policy()
    act = slow.act

    def sleepy(carry, obs, frames, rng):
        time.sleep(0.02)
        return act(carry, obs, frames, rng)

    timings = {}
    t0 = time.perf_counter()
    E.run_tasks(["reach-v3"], E.HostPolicy("sleepy", slow.init, sleepy), range(2), max_steps=6, timings=timings)
    wall = time.perf_counter() - t0
    assert timings["steps"] == 6
    parts = {k: v for k, v in timings.items() if k != "steps"}
    assert set(parts) == {"build", "reset", "policy_init", "first_step", "obs", "render", "policy", "env_step"}
    assert all(v >= 0 for v in parts.values()) and sum(parts.values()) <= wall
    assert sum(parts.values()) > 0.8 * wall
    assert timings["policy"] >= 5 * 0.02 and timings["render"] < 0.02   # 5 later steps; no frames asked for


def test_an_image_model_keeps_its_training_renderer():
    meta = {"frame_renderers": ["opengl"]}
    E.check_frame_renderer(meta, "native")
    with pytest.raises(ValueError, match="trained on frames from opengl; --backend warp renders with warp: "
                                         "use --backend native"):
        E.check_frame_renderer(meta, "warp")
    E.check_frame_renderer({"frame_renderers": ["opengl", "warp"]}, "warp")
    E.check_frame_renderer({}, "warp")                       # nothing recorded: not checked


def test_run_tasks_returns_sum_each_episodes_rewards_until_it_ends():
    """The loop's returns against a hand loop over the same env: each seed's rewards summed
    up to and including its last step (the expert's reach episodes end at different steps,
    so a reward counted after the end, or one missed, changes the sum)."""
    from envs.metaworld.variations import eval_variations

    seeds = range(3)
    out = E.run_tasks(["reach-v3"], E.expert_policy(), seeds, max_steps=80)["reach-v3"]
    env = E.make_env("reach-v3", 3, "native", 80)
    policy = E.expert_policy()
    carry = policy.init(["reach-v3"] * 3)
    s = env.reset(eval_variations("reach-v3", list(seeds)))
    total, steps = np.zeros(3), np.zeros(3, int)
    while not np.all(s.done):
        obs = {k: np.asarray(getattr(s, k)) for k in ("obs", "proprio", "steps")}
        a, carry = policy.act(carry, obs, None, None)
        live = ~np.asarray(s.done)
        s = env.step(s, a)
        total += np.where(live, np.asarray(s.reward), 0.0)
        steps += live
    assert len(set(steps.tolist())) > 1           # the seeds' episodes end at different steps
    np.testing.assert_array_equal(out["length"], steps)
    np.testing.assert_allclose(out["ret"], total, rtol=1e-6)


def _frame_steered_expert(log=None, sleep=0.0):
    """The expert, its first action steered by a hash of each env's frame: an env given
    another state's frame (a lane's frames drawn before its step) moves differently."""
    import time

    base = E.expert_policy()

    def act(carry, obs, frames, rng):
        t0 = time.perf_counter()
        time.sleep(sleep)
        a, carry = base.act(carry, obs, None, rng)
        a = np.array(a, copy=True)
        a[:, 0] = np.clip(a[:, 0] + 0.3 * np.sin(1e3 * frames.reshape(len(a), -1).mean(1)), -1, 1)
        if log is not None:
            log.append(("act", t0, time.perf_counter()))
        return a, carry

    return E.HostPolicy("steered", base.init, act, needs_frames=True)


def _overlaps(log, kind: str) -> int:
    """How many (act, `kind`) pairs of the log's (kind, start, end) calls overlap in time."""
    acts = [(a, b) for k, a, b in log if k == "act"]
    others = [(a, b) for k, a, b in log if k == kind]
    return sum(a0 < b1 and b0 < a1 for a0, a1 in acts for b0, b1 in others)


def test_lanes_give_the_same_episodes_as_one_lane():
    """lanes=2: the seeds in two lanes, each lane's frames drawn while the other acts and
    steps; every episode is the one a single lane gives, frames included (the policy is
    steered by them, so a frame of the wrong step changes the episode)."""
    names = ["reach-v3", "push-v3"]
    one = E.run_tasks(names, _frame_steered_expert(), range(3), max_steps=12)
    two = E.run_tasks(names, _frame_steered_expert(), range(3), max_steps=12, lanes=2)
    # and with each lane's physics stepped behind the next lane's policy
    behind = E.run_tasks(names, _frame_steered_expert(), range(3), max_steps=12, lanes=2, step_behind=True)
    for name in names:
        for other in (two, behind):
            np.testing.assert_array_equal(one[name]["length"], other[name]["length"])
            np.testing.assert_array_equal(one[name]["success"], other[name]["success"])
            np.testing.assert_allclose(one[name]["ret"], other[name]["ret"], rtol=1e-6)
    plain = E.run_tasks(names, E.expert_policy(), range(3), max_steps=12)
    assert not np.allclose(plain["push-v3"]["ret"], one["push-v3"]["ret"], rtol=1e-6)  # the frames steer


def test_lanes_draw_the_next_lanes_frames_while_one_acts(monkeypatch):
    """With two lanes a lane's frames are drawn while the other lane's policy runs (the
    overlap the lanes are for); with one lane drawing and acting take turns."""
    import time

    from envs.metaworld.render import RenderFarm

    log = []
    draw = RenderFarm.render

    def logged(self, envs):
        t0 = time.perf_counter()
        out = draw(self, envs)
        log.append(("render", t0, time.perf_counter()))
        return out

    monkeypatch.setattr(RenderFarm, "render", logged)

    def overlaps():
        return _overlaps(log, "render")

    E.run_tasks(["reach-v3"], _frame_steered_expert(log, sleep=0.05), range(2), max_steps=4)
    assert overlaps() == 0 and len(log) == 8
    log.clear()
    E.run_tasks(["reach-v3"], _frame_steered_expert(log, sleep=0.05), range(2), max_steps=4, lanes=2)
    assert len(log) == 16 and overlaps() >= 6   # every act but the last's


def test_lanes_step_one_lanes_physics_while_the_next_lane_acts(monkeypatch):
    """step_behind: a lane's physics runs behind, on a helper thread while the next lane's
    policy runs; without it (one lane or two) stepping and acting take turns. The episodes
    stay a single lane's, so the frames drawn ahead waited for their lane's step."""
    import threading
    import time

    from envs.metaworld.native import NativeEnv

    log, threads = [], set()
    step = NativeEnv.step

    def logged(self, state, action):
        t0 = time.perf_counter()
        time.sleep(0.02)  # long enough to be caught overlapping an act, if it does
        out = step(self, state, action)
        log.append(("step", t0, time.perf_counter()))
        threads.add(threading.current_thread().name)
        return out

    monkeypatch.setattr(NativeEnv, "step", logged)

    def overlaps():
        return _overlaps(log, "step")

    names = ["reach-v3", "push-v3"]
    # (acts of 0.2 s: longer than the next lane's frames take on a CPU's software GL, so the
    # next act starts while the step behind still runs)
    one = E.run_tasks(names, _frame_steered_expert(log, sleep=0.2), range(2), max_steps=3)
    assert overlaps() == 0 and len(log) == 3 + 3 * 2  # 3 acts, 3 steps of each task
    log.clear()
    E.run_tasks(names, _frame_steered_expert(log, sleep=0.2), range(2), max_steps=3, lanes=2)
    assert overlaps() == 0 and len(log) == 6 + 6 * 2
    log.clear()
    threads.clear()
    two = E.run_tasks(names, _frame_steered_expert(log, sleep=0.2), range(2), max_steps=3, lanes=2,
                      step_behind=True)
    assert len(log) == 6 + 6 * 2
    # each lane's steps (both tasks) overlap the next act, but for the last lane's last ones
    # and, in round 0, the second lane's (queued behind the first lane's first-call compile)
    assert overlaps() >= 2 * 4
    assert threading.main_thread().name not in threads
    for name in names:
        np.testing.assert_array_equal(one[name]["length"], two[name]["length"])
        np.testing.assert_allclose(one[name]["ret"], two[name]["ret"], rtol=1e-6)


def test_lanes_reject_bad_settings():
    with pytest.raises(ValueError, match="lanes must be an int >= 1"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, lanes=0)
    with pytest.raises(ValueError, match="needs backend native"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, lanes=2, backend="mjx")
    with pytest.raises(ValueError, match="video"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, lanes=2, video=True)
    with pytest.raises(ValueError, match="step_behind .* needs lanes >= 2, got 1"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, step_behind=True)
    assert E.main(["--reference", "expert", "--tasks", "reach", "--step-behind"]) == 2
    assert E.main(["--reference", "expert", "--tasks", "reach", "--lanes", "0"]) == 2
    assert E.main(["--reference", "expert", "--tasks", "reach", "--lanes", "2", "--backend", "mjx"]) == 2
    # more lanes than seeds: one lane a seed
    out = E.run_tasks(["reach-v3"], _frame_steered_expert(), range(2), max_steps=3, lanes=5)
    assert list(out["reach-v3"]["length"]) == [3, 3]
