"""dm_jax/data/minari_io.py and its CLIs: episode datasets round-trip through Minari
(`minari.load_dataset` from a local datasets path, no network): observations, actions, rewards,
terminations/truncations, and the task and prompt in the metadata."""

import minari
import numpy as np
import pytest

from dm_jax.data import DatasetError, DatasetWriter, Episode, EpisodeDataset, write_synthetic_dataset
from dm_jax.data import import_minari as import_cli
from dm_jax.data.minari_io import METADATA_KEY, export_minari, import_minari
from dm_jax.tokenize import habitat_action
from envs import minari_export as export_cli
from envs.gym_envs import dataset_env_spec

pytestmark = pytest.mark.filterwarnings("ignore:.*(is set to None|env_spec is None):UserWarning")


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_synthetic_dataset_round_trips_through_minari(tmp_path, minari_root, capsys):
    src = write_synthetic_dataset(tmp_path / "src", 3, seed=0, frame_size=16)
    argv = ["--format", "minari", str(tmp_path / "src"), "dualmind/synth-v0", "--raw-images", "--no-progress"]
    assert export_cli.main([*argv, "--minari-root", str(minari_root)]) == 0
    assert "3 episodes" in capsys.readouterr().out
    ds = minari.load_dataset("dualmind/synth-v0")
    assert ds.total_episodes == 3 and ds.total_steps == sum(len(src.episode(i)) for i in range(3))
    meta = ds.storage.metadata[METADATA_KEY]
    assert meta["domain"] == "metaworld" and meta["tasks"] == {
        src.meta(i)["task"]: src.meta(i)["prompt_text"] for i in range(3)
    }
    episode_meta = list(ds.storage.get_episode_metadata(range(3)))
    for i, ep in enumerate(ds.iterate_episodes()):
        want = src.episode(i)
        n = len(want)
        assert ep.observations["state"].shape == (n + 1, 39) and ep.observations["image"].shape == (n + 1, 16, 16, 3)
        np.testing.assert_array_equal(ep.observations["state"][:n], want.state[:, :39])
        np.testing.assert_array_equal(ep.observations["image"][:n], want.frames)
        np.testing.assert_array_equal(ep.observations["goal_image"][0], want.prompt_image)
        np.testing.assert_array_equal(ep.actions, want.action[:, 1:])
        np.testing.assert_allclose(ep.rewards, want.reward)
        assert ep.terminations[-1] == want.success[-1] and ep.truncations[-1] != want.success[-1]
        assert not ep.terminations[:-1].any() and not ep.truncations[:-1].any()
        assert episode_meta[i]["task"] == want.task and episode_meta[i]["prompt_text"] == want.prompt_text
        assert episode_meta[i]["seed"] == want.seed
    # and back: the same episodes
    assert import_cli.main(["dualmind/synth-v0", str(tmp_path / "back"), "--image-format", "raw", "--no-progress"]) == 0
    back = EpisodeDataset(tmp_path / "back")
    for i in range(3):
        a, b = src.episode(i), back.episode(i)
        assert (a.task, a.prompt_text, a.seed, a.extra) == (b.task, b.prompt_text, b.seed, b.extra)
        for field in ("state", "action", "reward", "success", "timestep", "frames", "prompt_image"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_collected_metaworld_episodes_export(tmp_path, minari_root):
    from envs.metaworld.collect import collect

    data = str(tmp_path / "reach")
    collect(["reach-v3"], data, 2, obs="state", batch=2, full_return_episodes=0, progress_bar=False, log=lambda *a: 0)
    src = EpisodeDataset(data)
    ds = export_minari(data, "dualmind/reach-v0", progress=False)
    assert ds.total_episodes == len(src) == 2
    assert set(ds.observation_space.spaces) == {"state"}  # state-only data, no prompt image
    assert ds.storage.metadata[METADATA_KEY]["tasks"] == {"reach-v3": src.meta(0)["prompt_text"]}
    for i, ep in enumerate(ds.iterate_episodes()):
        want = src.episode(i)
        np.testing.assert_array_equal(ep.observations["state"][:-1], want.state[:, :39])
        np.testing.assert_array_equal(ep.observations["state"][-1], want.state[-1, :39])  # repeated final obs
        assert ep.terminations[-1] and ep.infos["success"][-1]


def _maze_dataset(root, n=2, size=32):
    rng = np.random.default_rng(0)
    with DatasetWriter(root, fsync=False) as w:
        for k in range(n):
            steps = 4 + k
            w.append(
                Episode(
                    task="Convoy",
                    domain="maze",
                    state=np.zeros((steps, 44), np.float32),
                    action=habitat_action(rng.integers(0, 4, steps)),
                    reward=rng.normal(size=steps),
                    success=np.arange(steps) == steps - 1,
                    frames=rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8),
                    prompt_image=rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                    seed=k,
                )
            )
    return EpisodeDataset(root)


def test_maze_actions_are_discrete(tmp_path, minari_root):
    src = _maze_dataset(tmp_path / "maze", size=8)
    ds = export_minari(tmp_path / "maze", "dualmind/maze-v0", jpeg_images=False, progress=False)
    assert ds.action_space.n == 4 and set(ds.observation_space.spaces) == {"image", "goal_image"}
    for i, ep in enumerate(ds.iterate_episodes()):
        np.testing.assert_array_equal(ep.actions, np.rint(src.episode(i).action[:, 0] * 5))
    back = import_minari("dualmind/maze-v0", tmp_path / "back", image_format="raw", progress=False)
    assert back.domain == "maze"
    for i in range(2):
        np.testing.assert_array_equal(back.episode(i).action, src.episode(i).action)
        np.testing.assert_array_equal(back.episode(i).frames, src.episode(i).frames)


def test_errors_name_the_problem(tmp_path, minari_root, capsys):
    write_synthetic_dataset(tmp_path / "src", 1, seed=0, frame_size=0)
    export_minari(tmp_path / "src", "dualmind/once-v0", progress=False)
    with pytest.raises(ValueError, match="already exists"):
        export_minari(tmp_path / "src", "dualmind/once-v0", progress=False)
    assert export_cli.main(["--format", "minari", str(tmp_path / "none"), "dualmind/x-v0", "--no-progress"]) == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(DatasetError, match="already holds"):
        import_minari("dualmind/once-v0", tmp_path / "src", progress=False)


def test_a_truncated_minari_file_is_one_line_naming_it(tmp_path, minari_root, capsys):
    write_synthetic_dataset(tmp_path / "src", 2, seed=0, frame_size=0)
    ds = export_minari(tmp_path / "src", "dualmind/cut-v0", progress=False)
    (path,) = [p for p in (minari_root / "dualmind" / "cut-v0").rglob("*.hdf5")]
    assert str(path).startswith(str(ds.spec.data_path))
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])  # what an interrupted copy leaves
    assert import_cli.main(["dualmind/cut-v0", str(tmp_path / "back"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {path}: ") and "truncated" in err, err
    assert not (tmp_path / "back").exists()  # nothing half-imported left behind


def test_the_export_records_its_env_so_minari_recovers_it(tmp_path, minari_root):
    """A maze dataset exports the spec of DualMind/Maze-v0 over its scenes at its frame size,
    a one-task Meta-World dataset that task's id: `recover_environment()` builds a working env
    whose actions are the dataset's."""
    _maze_dataset(tmp_path / "maze")
    ds = export_minari(tmp_path / "maze", "dualmind/maze-env-v0", progress=False, env_spec=dataset_env_spec)
    assert ds.spec.env_spec.id == "DualMind/Maze-v0" and ds.spec.env_spec.kwargs["scenes"] == ["Convoy"]
    env = minari.load_dataset("dualmind/maze-env-v0").recover_environment()
    assert env.action_space == ds.action_space
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (32, 32, 3) and obs in env.observation_space
    env.step(env.action_space.sample())

    from envs.metaworld.collect import collect

    data = str(tmp_path / "reach")
    collect(["reach-v3"], data, 1, obs="state", batch=1, full_return_episodes=0, progress_bar=False, log=lambda *a: 0)
    ds = export_minari(data, "dualmind/reach-env-v0", progress=False, env_spec=dataset_env_spec)
    assert ds.spec.env_spec.id == "DualMind/MetaWorld-reach-v3"
    env = ds.recover_environment(threads=1)
    assert env.action_space == ds.action_space
    obs, _ = env.reset(seed=0)
    assert obs.shape == (39,)
    env.step(env.action_space.sample())
    env.close()


def test_images_round_trip_bit_exact_with_the_default_flags(tmp_path, minari_root):
    """JPEG frames go to Minari as the bytes stored (not decoded and encoded again), and come
    back as those bytes; goal images go as PNG (lossless): the round trip is bit-exact. A
    plain h5py reader decodes the stored bytes as docs/ecosystem.md says."""
    import cv2
    import h5py

    src = write_synthetic_dataset(tmp_path / "src", 3, seed=0, frame_size=48)
    assert src.image_format == "jpeg"
    ds = export_minari(tmp_path / "src", "dualmind/exact-v0", progress=False)
    assert import_cli.main(["dualmind/exact-v0", str(tmp_path / "back"), "--no-progress"]) == 0
    back = EpisodeDataset(tmp_path / "back")
    assert back.image_format == "jpeg"
    for i in range(len(src)):
        a, b = src.episode(i), back.episode(i)
        np.testing.assert_array_equal(b.frames, a.frames)
        np.testing.assert_array_equal(b.prompt_image, a.prompt_image)
        assert back.frame_bytes(i) == src.frame_bytes(i)
    # Minari's own reader sees the same pixels (it decodes the same bytes) ...
    first = next(iter(minari.load_dataset("dualmind/exact-v0").iterate_episodes()))
    np.testing.assert_array_equal(first.observations["goal_image"][0], src.prompt_image(0))
    assert np.abs(first.observations["image"][:-1].astype(int) - src.episode(0).frames).max() <= 1  # PIL vs OpenCV
    # ... and so does h5py with OpenCV, byte for byte what the dataset stores
    (path,) = (minari_root / "dualmind" / "exact-v0").rglob("*.hdf5")
    with h5py.File(path, "r") as f:
        stored = f["episode_0/observations/image"]
        assert bytes(stored[0]) == src.frame_bytes(0)[0] and len(stored) == len(src.episode(0)) + 1
        decode = lambda blob: cv2.cvtColor(cv2.imdecode(blob, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)  # noqa: E731
        rgb, goal = decode(stored[0]), decode(f["episode_0/observations/goal_image"][0])
    np.testing.assert_array_equal(rgb, src.episode(0).frames[0])
    np.testing.assert_array_equal(goal, src.prompt_image(0))
    assert ds.storage.metadata.get("jpeg_encoding") is not False
