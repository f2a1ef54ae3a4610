"""eval.metaworld: the expert score over full-horizon returns, reference policies, the plain loop and the
lanes (eval.metaworld.runner), the CLI and its errors."""

import json
import math

import numpy as np
import pytest

from eval import metaworld as E
from eval.metaworld import runner as R


def test_expert_return_is_the_best_window_mean():
    r = [1.0, 5.0, 3.0, 9.0, 0.0]
    assert E.expert_return(r, 2) == pytest.approx(6.0)  # (3 + 9) / 2
    assert E.expert_return(r, 3) == pytest.approx(17 / 3)  # (5 + 3 + 9) / 3
    assert E.expert_return(r, 100) == pytest.approx(3.6)  # fewer than W: the mean of all
    assert E.expert_return(r, 1) == 9.0
    with pytest.raises(ValueError):
        E.expert_return([], 5)
    assert E.expert_score(50.0, 100.0) == 0.5 and math.isnan(E.expert_score(1.0, 0.0))


def _zero_policy():
    return E.Policy(
        "zero",
        lambda task_of_env: None,
        lambda carry, obs, key: (np.zeros((obs["obs"].shape[0], 4), np.float32), carry),
    )


def test_reference_policies_batched_over_seeds():
    """Every episode runs the full 500 steps, the expert's too (the reference of the score
    here is a fresh expert run on the same seeds), so a policy that never succeeds collects
    rewards over as many steps as the expert: it cannot outscore it."""
    rows = E.evaluate_policies(
        ["reach-v3"], [E.expert_policy(), E.random_policy(), _zero_policy()], range(3), log=lambda *a: None
    )
    by = {r["policy"]: r for r in rows}
    assert by["expert"]["sr"] == 1.0 and by["expert"]["expert_score"] == pytest.approx(1.0)
    for failing in ("random", "zero"):
        assert by[failing]["sr"] == 0.0 and by[failing]["per_seed"]["first_success"] == [-1] * 3
        assert by[failing]["expert_score"] < 1.0 and by[failing]["expert_score"] < by["expert"]["expert_score"]
    assert all(r["per_seed"]["length"] == [500] * 3 for r in rows)  # past the first success too
    assert all(0 < n < 500 for n in by["expert"]["per_seed"]["first_success"])
    # seeds are upstream's variations: the same seed gives the same episode
    again = E.evaluate_policies(["reach-v3"], [E.expert_policy()], [2], log=lambda *a: None)
    assert again[0]["per_seed"]["ret"][0] == pytest.approx(by["expert"]["per_seed"]["ret"][2], rel=1e-6)


def test_cli_writes_tables_and_rejects_bad_input(tmp_path, capsys):
    js, md = tmp_path / "r.json", tmp_path / "r.md"
    assert (
        E.main(
            [
                "--checkpoint",
                "none",
                "--reference",
                "expert",
                "--tasks",
                "push",
                "--seeds",
                "2",
                "--json",
                str(js),
                "--markdown",
                str(md),
            ]
        )
        == 0
    )
    out = json.loads(js.read_text())
    assert out["rows"][0]["task"] == "push-v3" and out["means"]["expert"]["sr"] == 1.0
    assert "| push-v3 |" in md.read_text()
    assert E.main(["--reference", "expert", "--tasks", "psh"]) == 2
    assert "unknown Meta-World task" in capsys.readouterr().err
    assert E.main(["--reference", "expert", "--tasks", "push", "--seeds", "51"]) == 2
    assert E.main(["--checkpoint", "none", "--tasks", "push"]) == 2  # nothing to evaluate
    assert (
        E.main(["--checkpoint", "none", "--reference", "expert", "--tasks", "push", "--expert-data", str(tmp_path)])
        == 2
    )
    assert (
        E.main(
            ["--checkpoint", "none", "--reference", "expert", "--tasks", "push", "--backend", "mjx", "--video", "x.gif"]
        )
        == 2
    )


def test_video_of_expert_episodes(tmp_path):
    from PIL import Image

    gif = tmp_path / "ep.gif"
    assert (
        E.main(
            ["--checkpoint", "none", "--reference", "expert", "--tasks", "reach", "--seeds", "2", "--video", str(gif)]
        )
        == 0
    )
    im = Image.open(gif)
    assert im.size == (2 * 224, 224) and im.n_frames > 5  # two episodes side by side


def _progress_file(root, **tasks):
    from envs.metaworld import collect

    root.mkdir()
    (root / collect.PROGRESS_FILE).write_text(json.dumps(tasks))
    return str(root)


def test_expert_score_from_collected_data(tmp_path):
    """--expert-data: the collection's full-horizon expert returns define the score; a
    dataset whose progress file predates them (returns of episodes stopped at their first
    success only) is refused, naming the dataset and the fix."""
    stats = dict(next=3, successes=3, failures=0, returns=[300.0, 280.0, 310.0], steps=240, seconds=1.0)
    data = _progress_file(tmp_path / "d", **{"reach-v3": dict(stats, full_returns=[4500.0, 4300.0, 4700.0])})
    returns = E.expert_returns_from_data(data)["reach-v3"]
    assert returns == [4500.0, 4300.0, 4700.0]
    rows = E.evaluate_policies(
        ["reach-v3"],
        [_zero_policy()],
        range(2),
        window=2,
        expert_data=E.expert_returns_from_data(data),
        log=lambda *a: None,
    )
    assert rows[0]["expert_return"] == pytest.approx(4500.0)  # (4300 + 4700) / 2
    assert rows[0]["expert_score"] == pytest.approx(rows[0]["ret"] / 4500.0)
    old = _progress_file(tmp_path / "old", **{"reach-v3": stats})
    with pytest.raises(
        ValueError,
        match=rf"{old}: .* no full-horizon expert returns \(full_returns\) for reach-v3.*"
        "recollect",
    ):
        E.expert_returns_from_data(old)
    assert E.main(["--checkpoint", "none", "--reference", "expert", "--tasks", "reach", "--expert-data", old]) == 2


class _StateRecordingAgent:
    """What model_policy asks of a dm_jax.agent.Agent: a state-only policy without prompts
    that records the states it is given and acts with zeros."""

    uses_images = False

    def __init__(self):
        self.seen = []

    def require_policy(self):
        pass

    def prompt_encoder(self, kind):
        return None

    def init_context(self, n):
        return None

    def prompt_for_texts(self, texts):
        return None

    def act(self, context, inputs, prompt, rng, *, domain, greedy):
        self.seen.append(np.asarray(inputs["state"]))
        return np.zeros((inputs["state"].shape[0], 4), np.float32), context


def test_goal_hidden_zeroes_the_goal_for_the_model_only(tmp_path):
    """--goal-hidden: the model's state input has zeros where the goal is; the env (and so
    the reference experts) still observe it. Collection stores hidden goals likewise."""
    from dm_jax.data import EpisodeDataset
    from envs.metaworld import collect

    for hidden in (False, True):
        agent = _StateRecordingAgent()
        E.run_tasks(["reach-v3"], E.model_policy(agent, goal_hidden=hidden), [0], max_steps=5)
        goal = np.stack(agent.seen)[:, :, 36:39]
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
    assert one["reach-v3"]["success"].all()  # episodes that succeed are among them


def test_run_tasks_wall_time_breakdown(monkeypatch):
    """timings says where the wall time went: on a clock that only the policy advances (1 s a
    call), the policy's calls after the first step land under policy, the first step's under
    first_step, and nothing elsewhere; the loop counts its steps. Plain loop and lanes alike."""
    import functools

    now = [0.0]
    monkeypatch.setattr(R, "Stopwatch", functools.partial(R.Stopwatch, clock=lambda: now[0]))
    base = E.random_policy()

    def ticking(carry, obs, key):
        now[0] += 1.0
        return base.act(carry, obs, key)

    policy = E.Policy("ticking", base.init, ticking)
    zero = dict.fromkeys(("build", "reset", "policy_init", "obs", "render", "env_step"), 0.0)
    for lanes in (1, 2):
        timings = {}
        E.run_tasks(["reach-v3"], policy, range(2), max_steps=6, lanes=lanes, timings=timings)
        assert timings == dict(zero, first_step=1.0 * lanes, policy=5.0 * lanes, steps=6)


def test_an_image_model_keeps_its_training_renderer():
    meta = {"frame_renderers": ["opengl"]}
    E.check_frame_renderer(meta, "native")
    with pytest.raises(
        ValueError, match="trained on frames from opengl; --backend warp renders with warp: use --backend native"
    ):
        E.check_frame_renderer(meta, "warp")
    E.check_frame_renderer({"frame_renderers": ["opengl", "warp"]}, "warp")
    E.check_frame_renderer({}, "warp")  # nothing recorded: not checked


def _there_and_away():
    """The expert until step 70, then the hand driven away from the goal: reach's success
    comes and goes."""
    base = E.expert_policy()

    def act(carry, obs, key):
        a, carry = base.act(carry, obs, key)
        away = np.clip(100 * (obs["obs"][:, :3] - obs["obs"][:, 36:39]), -1, 1)
        late = obs["steps"][:, None] >= 70
        return np.where(late, np.concatenate([away, np.zeros((len(a), 1))], 1), a).astype(np.float32), carry

    return E.Policy("there-and-away", base.init, act)


def test_returns_cover_the_full_horizon_and_success_counts_at_any_step():
    """The loop's returns against a hand loop over the same env: every seed's episode runs
    all its steps past its first success, and its return sums every step's reward. A success
    that is lost again (the hand leaves the goal) still counts."""
    from envs.metaworld.variations import eval_variations

    seeds, horizon = range(2), 120
    out = E.run_tasks(["reach-v3"], _there_and_away(), seeds, max_steps=horizon)["reach-v3"]
    env = R.make_env("reach-v3", 2, "native", horizon, stop_on_success=False)
    policy = _there_and_away()
    carry = policy.init(["reach-v3"] * 2)
    s = env.reset(eval_variations("reach-v3", list(seeds)))
    total, first = np.zeros(2), np.full(2, -1)
    for t in range(horizon):
        obs = {k: np.asarray(getattr(s, k)) for k in ("obs", "proprio", "steps")}
        a, carry = policy.act(carry, obs, None)
        s = env.step(s, a)
        total += np.asarray(s.reward)
        first = np.where((first < 0) & np.asarray(s.success), t + 1, first)
    assert np.all(s.done) and not np.asarray(s.success).any()  # the horizon ended it, away from the goal
    assert np.all((0 < first) & (first < 70))
    np.testing.assert_array_equal(out["length"], [horizon] * 2)
    np.testing.assert_array_equal(out["first_success"], first)
    np.testing.assert_array_equal(out["success"], [1.0, 1.0])
    np.testing.assert_allclose(out["ret"], total, rtol=1e-6)


def _frame_steered_expert():
    """The expert, its first action steered by a hash of each env's frame: an env given
    another state's frame (a lane's frames drawn before its step) moves differently."""
    base = E.expert_policy()

    def act(carry, obs, key):
        a, carry = base.act(carry, obs, key)
        a = np.array(a, copy=True)
        a[:, 0] = np.clip(a[:, 0] + 0.3 * np.sin(1e3 * obs["frames"].reshape(len(a), -1).mean(1)), -1, 1)
        return a, carry

    return E.Policy("steered", base.init, act, needs_frames=True)


def test_lanes_give_the_same_episodes_as_one_lane():
    """lanes=2: the seeds in two lanes, each lane's frames drawn while the other acts and
    steps; every episode is the one a single lane gives, frames included (the policy is
    steered by them, so a frame of the wrong step changes the episode)."""
    names = ["reach-v3", "push-v3"]
    one = E.run_tasks(names, _frame_steered_expert(), range(3), max_steps=12)
    two = E.run_tasks(names, _frame_steered_expert(), range(3), max_steps=12, lanes=2)
    for name in names:
        for key in ("length", "success", "first_success"):
            np.testing.assert_array_equal(one[name][key], two[name][key])
        np.testing.assert_allclose(one[name]["ret"], two[name]["ret"], rtol=1e-6)
    plain = E.run_tasks(names, E.expert_policy(), range(3), max_steps=12)
    assert not np.allclose(plain["push-v3"]["ret"], one["push-v3"]["ret"], rtol=1e-6)  # the frames steer


def test_lanes_draw_the_next_lanes_frames_while_one_acts(monkeypatch):
    """With two lanes the next lane's frames are drawn on a helper thread while a lane's
    policy runs: every act but the last waits for such a draw to begin, which only a draw
    that does not wait for the act can give (one drawn on the loop's thread, before or
    after the act, never releases it). With one lane every draw is the loop's, between acts."""
    import threading

    from envs.metaworld.render import RenderFarm

    log, helper_draws = [], threading.Semaphore(0)
    draw = RenderFarm.render

    def logged(self, envs):
        on_helper = threading.current_thread() is not threading.main_thread()
        log.append("helper draw" if on_helper else "draw")
        if on_helper:
            helper_draws.release()
        return draw(self, envs)

    monkeypatch.setattr(RenderFarm, "render", logged)
    horizon, base = 3, E.expert_policy()

    def waiting_policy(lanes: int):
        inits = []

        def init(task_of_env):
            inits.append(len(inits))
            return inits[-1], base.init(task_of_env)

        def act(carry, obs, key):
            lane, inner = carry
            log.append(f"act {lane}")
            last = lane == lanes - 1 and obs["steps"][0] == horizon - 1
            if lanes > 1 and not last:
                assert helper_draws.acquire(timeout=300), "no frames were drawn beside this act"
            a, inner = base.act(inner, obs, key)
            return a, (lane, inner)

        return E.Policy("waiting", init, act, needs_frames=True)

    E.run_tasks(["reach-v3"], waiting_policy(1), range(2), max_steps=horizon)
    assert log == ["draw", "act 0"] * horizon
    log.clear()
    E.run_tasks(["reach-v3"], waiting_policy(2), range(2), max_steps=horizon, lanes=2)
    acts = [e for e in log if e.startswith("act")]
    assert acts == ["act 0", "act 1"] * horizon
    # lane 0's first frames are the loop's; then each act but the last had the next lane's drawn beside it
    assert log.count("draw") == 1 and log.count("helper draw") == 2 * horizon - 1


def test_lanes_reject_bad_settings():
    with pytest.raises(ValueError, match="lanes must be an int >= 1"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, lanes=0)
    with pytest.raises(ValueError, match="needs backend native"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, lanes=2, backend="mjx")
    with pytest.raises(ValueError, match="video"):
        E.run_tasks(["reach-v3"], E.random_policy(), range(2), max_steps=2, lanes=2, video=True)
    with pytest.raises(SystemExit) as exit_:  # argparse refuses a count below 1
        E.main(["--checkpoint", "none", "--reference", "expert", "--tasks", "reach", "--lanes", "0"])
    assert exit_.value.code == 2
    assert (
        E.main(
            ["--checkpoint", "none", "--reference", "expert", "--tasks", "reach", "--lanes", "2", "--backend", "mjx"]
        )
        == 2
    )
    # more lanes than seeds: one lane a seed
    out = E.run_tasks(["reach-v3"], _frame_steered_expert(), range(2), max_steps=3, lanes=5)
    assert list(out["reach-v3"]["length"]) == [3, 3]
