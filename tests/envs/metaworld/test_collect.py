"""Meta-World expert collection: dataset contents, o_t/a_t pairing, resume, rendering."""

import json
import os

import jax
import numpy as np
import pytest

from dm_jax.data import EpisodeDataset, make_loader
from envs.metaworld import collect as C
from envs.metaworld import registry
from envs.metaworld.native import NativeEnv
from envs.metaworld.render import Renderer
from envs.metaworld.variations import sample_variations


def _episodes(root):
    ds = EpisodeDataset(root)
    return {(ds.meta(i)["task"], ds.meta(i)["seed"]): ds.episode(i) for i in range(len(ds))}


def test_state_collection_pairs_obs_with_actions_and_resumes(tmp_path):
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    rows = C.collect(["reach-v3", "push-v3"], full, 3, obs="state", batch=2, progress_bar=False, log=lambda *a: None)
    assert [r["task"] for r in rows] == ["reach-v3", "push-v3"]
    assert all(r["episodes"] == 3 and r["expert_sr"] == 1.0 for r in rows)
    # an "interrupted" run (1 episode per task), then resumed to 3: the same episodes
    C.collect(["reach-v3", "push-v3"], part, 1, obs="state", batch=2, progress_bar=False, log=lambda *a: None)
    C.collect(["reach-v3", "push-v3"], part, 3, obs="state", batch=2, progress_bar=False, log=lambda *a: None)
    a, b = _episodes(full), _episodes(part)
    assert set(a) == set(b) == {(t, k) for t in ("reach-v3", "push-v3") for k in range(3)}
    for key in a:
        np.testing.assert_array_equal(a[key].state, b[key].state)
        np.testing.assert_array_equal(a[key].action, b[key].action)
    # docs/design.md, Data protocol: step t holds o_t and the action taken from it; the episode ends at first success
    ep = a[("push-v3", 1)]
    rv = np.asarray(ep.extra["rand_vec"])
    np.testing.assert_allclose(rv, sample_variations(NativeEnv("push-v3", 1).task, 0, [1])[0])
    env = NativeEnv("push-v3", 1)
    s = env.reset(rv[None])
    np.testing.assert_allclose(ep.state[0, :39], np.asarray(s.obs[0]), atol=1e-6)
    assert ep.action[:, 0].max() == 0.0 and np.abs(ep.action).max() <= 1.0  # [0, a1..a4]
    s = env.step(s, ep.action[:1, 1:])
    np.testing.assert_allclose(ep.state[1, :39], np.asarray(s.obs[0]), atol=1e-6)
    assert ep.success[-1] and not ep.success[:-1].any()
    assert ep.prompt_text == registry.DESCRIPTIONS["push-v3"]
    summary = json.load(open(os.path.join(full, "collect_summary.json")))
    assert summary[0]["episodes"] == 3 and summary[0]["steps"] > 0


def test_failed_expert_episodes_are_counted_not_written(tmp_path, monkeypatch):
    # A policy that never moves cannot succeed: every episode is counted as a failure.
    env = NativeEnv("push-v3", 2, max_steps=20)
    steps, ok, returns = C.run_wave(
        env, lambda obs: np.zeros((obs.shape[0], 4), np.float32), sample_variations(env.task, 0, [0, 1])
    )
    assert not ok.any() and all(len(s["action"]) == 20 for s in steps)
    np.testing.assert_allclose(returns, [np.sum(s["reward"]) for s in steps], rtol=1e-6)


def test_first_episodes_record_full_horizon_returns_and_store_the_same_steps(tmp_path):
    """Episodes [0, N) run all 500 steps for their full-horizon return (the expert score's
    reference), while the dataset still ends each at its first success."""
    full, short = str(tmp_path / "full"), str(tmp_path / "short")
    quiet = dict(obs="state", batch=2, progress_bar=False, log=lambda *a: None)
    C.collect(["reach-v3"], full, 3, full_return_episodes=2, **quiet)
    C.collect(["reach-v3"], short, 3, full_return_episodes=0, **quiet)
    a, b = _episodes(full), _episodes(short)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key].state, b[key].state)
        np.testing.assert_array_equal(a[key].action, b[key].action)
    p_full, p_short = C.load_progress(full)["reach-v3"], C.load_progress(short)["reach-v3"]
    assert p_full["returns"] == p_short["returns"] and p_short["full_returns"] == []
    assert len(p_full["full_returns"]) == 2
    # the full-horizon return of episode 0, by a hand loop over all 500 steps of its variation
    env = NativeEnv("reach-v3", 1, stop_on_success=False)
    expert = C.on_cpu(jax.jit(jax.vmap(env.task.expert)))
    s = env.reset(np.asarray(a[("reach-v3", 0)].extra["rand_vec"])[None])
    total = 0.0
    for _ in range(500):
        s = env.step(s, np.clip(np.asarray(expert(np.asarray(s.obs))), -1, 1).astype(np.float32))
        total += float(s.reward[0])
    assert bool(s.done[0])
    np.testing.assert_allclose(p_full["full_returns"][0], total, rtol=1e-5)
    # reward keeps coming after the first success: the full return exceeds the stored one
    assert p_full["full_returns"][0] > 2 * p_full["returns"][0]
    summary = json.load(open(os.path.join(full, "collect_summary.json")))
    assert summary[0]["full_return_episodes"] == 2


def test_image_collection_renders_corner2_frames(tmp_path):
    out = str(tmp_path / "img")
    C.collect(["reach-v3"], out, 2, obs="image", batch=2, progress_bar=False, log=lambda *a: None)
    ds = EpisodeDataset(out)
    ep = ds.episode(0)
    assert ep.frames.shape == (len(ep), 224, 224, 3) and ep.frames.dtype == np.uint8
    assert ep.frames.std() > 10  # a real picture, not a blank
    # the arm moves: first and last frames differ
    assert np.abs(ep.frames[0].astype(int) - ep.frames[-1].astype(int)).mean() > 0.5
    loader = make_loader([(ds, 1.0)], image_size=32, batch_size=2, seed=0, augment=False)
    batch = next(iter(loader))
    assert batch["image"].shape == (2, 6, 32, 32, 3) and batch["state"].shape == (2, 6, 44)
    loader.close()


def test_image_collection_with_render_procs_stores_the_same_frames(tmp_path):
    # frames drawn by worker processes (ProcessRenderFarm) are the in-process renderer's
    here, there = str(tmp_path / "here"), str(tmp_path / "there")
    for out, procs in ((here, 0), (there, 1)):
        C.collect(
            ["reach-v3"], out, 2, obs="image", batch=2, render_procs=procs, progress_bar=False, log=lambda *a: None
        )
    a, b = _episodes(here), _episodes(there)
    assert set(a) == set(b) == {("reach-v3", 0), ("reach-v3", 1)}
    for key in a:
        assert a[key].frames.shape[0] == len(a[key]) > 1
        np.testing.assert_array_equal(a[key].frames, b[key].frames)
        np.testing.assert_array_equal(a[key].state, b[key].state)


def test_renderer_is_upright_and_deterministic():
    env = NativeEnv("reach-v3", 1)
    env.reset(sample_variations(env.task, 0, [0]))
    r = Renderer(env)
    a, b = r.render(env), r.render(env)
    np.testing.assert_array_equal(a, b)
    # upright: the floor/table (bright) fills the bottom, the background (dark) the top
    img = a[0].astype(float).mean(-1)
    assert img[-40:].mean() > img[:40].mean()
    r.close()
    with pytest.raises(ValueError, match="camera"):
        Renderer(env, camera="nope")


def test_unknown_preset_task_and_obs_are_clear_errors(tmp_path):
    with pytest.raises(registry.UnknownTaskError):
        C.collect(["nope-v3"], str(tmp_path / "x"), 1, progress_bar=False)
    with pytest.raises(ValueError, match="obs"):
        C.collect(["reach-v3"], str(tmp_path / "x"), 1, obs="pixels", progress_bar=False)
    assert C.main(["--preset", "tiny", "--tasks", "nope", "--out", str(tmp_path / "y")]) == 2


def test_threaded_renderer_gives_the_same_frames():
    env = NativeEnv("pick-place-v3", 5)
    env.reset(sample_variations(env.task, 0, range(5)))
    one, three = Renderer(env), Renderer(env, threads=3)
    try:
        np.testing.assert_array_equal(three.render(env), one.render(env))
        np.testing.assert_array_equal(three.render(env, [4, 1]), one.render(env, [4, 1]))
        assert len({f.tobytes() for f in one.render(env)}) == 5  # five different variations
    finally:
        one.close()
        three.close()
    with pytest.raises(ValueError, match="threads"):
        Renderer(env, threads=0)


def test_render_farm_matches_one_renderer_per_env():
    from envs.metaworld.render import RenderFarm

    envs = [NativeEnv(n, 2) for n in ("reach-v3", "pick-place-v3", "door-open-v3")]
    for e in envs:
        e.reset(sample_variations(e.task, 0, range(2)))
    farm = RenderFarm(envs, threads=2)
    singles = [Renderer(e) for e in envs]
    try:
        np.testing.assert_array_equal(farm.render(envs), np.concatenate([r.render(e) for r, e in zip(singles, envs)]))
    finally:
        farm.close()
        for r in singles:
            r.close()


def test_tasks_collected_at_once_store_the_same_episodes(tmp_path):
    """tasks_at_once: tasks side by side on threads (the shared writer, progress file and bar
    behind a lock); every (task, episode) and the summary are those of one task after another."""
    names = ["reach-v3", "push-v3", "drawer-close-v3"]
    one, three = str(tmp_path / "one"), str(tmp_path / "three")
    rows1 = C.collect(names, one, 2, obs="image", batch=2, progress_bar=False, log=lambda *a: None)
    lines = []
    rows3 = C.collect(names, three, 2, obs="image", batch=2, progress_bar=False, log=lines.append, tasks_at_once=3)
    a, b = _episodes(one), _episodes(three)
    assert set(a) == set(b) == {(t, k) for t in names for k in range(2)}
    for key in a:
        for field in ("state", "action", "reward", "frames"):
            np.testing.assert_array_equal(getattr(a[key], field), getattr(b[key], field))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]
    assert strip(rows1) == strip(rows3) and [r["task"] for r in rows3] == names
    assert len(lines) == 3 and all(l.startswith(f"[{i + 1}/3]") for i, l in enumerate(lines))
    progress = json.load(open(os.path.join(three, C.PROGRESS_FILE)))
    assert {n: progress[n]["next"] for n in names} == dict.fromkeys(names, 2)


def test_a_failing_task_stops_the_others_and_the_collection_resumes(tmp_path, monkeypatch):
    """One task's error ends the tasks beside it after their current wave, is raised, and
    leaves a progress file from which a second run completes the same dataset."""
    names = ["reach-v3", "push-v3"]
    out, ref = str(tmp_path / "out"), str(tmp_path / "ref")
    C.collect(names, ref, 4, obs="state", batch=2, progress_bar=False, log=lambda *a: None)
    run_wave, collect_task, stops = C.run_wave, C.collect_task, []

    def seen_stop(*args, **kwargs):  # the collection's stop event, as each task is handed it
        stops.append(kwargs["stop"])
        return collect_task(*args, **kwargs)

    def failing(env, expert, rvs, renderer=None):
        if env.task.name == "push-v3":
            raise RuntimeError("push broke")
        assert stops[0].wait(timeout=300), "push's failure never stopped the collection"
        return run_wave(env, expert, rvs, renderer)  # reach's first wave ends after push failed

    monkeypatch.setattr(C, "collect_task", seen_stop)
    monkeypatch.setattr(C, "run_wave", failing)
    with pytest.raises(RuntimeError, match="push broke"):
        C.collect(names, out, 4, obs="state", batch=2, progress_bar=False, log=lambda *a: None, tasks_at_once=2)
    progress = json.load(open(os.path.join(out, C.PROGRESS_FILE)))
    assert progress["reach-v3"]["next"] == 2 and progress["push-v3"]["next"] == 0  # stopped after its wave
    monkeypatch.setattr(C, "run_wave", run_wave)
    C.collect(names, out, 4, obs="state", batch=2, progress_bar=False, log=lambda *a: None, tasks_at_once=2)
    a, b = _episodes(ref), _episodes(out)
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_array_equal(a[key].action, b[key].action)


def test_tasks_at_once_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="tasks_at_once must be an int >= 1"):
        C.collect(["reach-v3"], str(tmp_path / "a"), 1, obs="state", tasks_at_once=0, progress_bar=False)
    with pytest.raises(ValueError, match="needs backend native"):
        C.collect(
            ["reach-v3"], str(tmp_path / "b"), 1, obs="state", tasks_at_once=2, backend="warp", progress_bar=False
        )
