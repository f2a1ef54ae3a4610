"""What a hostile user does to the command lines, the data and the checkpoints: each case ends
in a one-line error naming the bad thing (or, for an interrupted job, in the result of an
unbroken one), and nothing already written is lost or altered. Tiny data and one tiny
training run shared by the training cases; a full disk is a faked ENOSPC (and a real small
tmpfs where this machine lets a test mount one)."""

import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from dm_jax import checkpoint as ckpt_lib
from dm_jax.data import DatasetError, DatasetWriter, Episode, EpisodeDataset, make_loader, write_synthetic_dataset
from dm_jax.data import episodes as episodes_lib
from dm_jax.lockfile import ExclusiveLock
from dm_jax.tokenize import ActionClippedWarning, metaworld_action
from dm_jax.weights import WeightError, load_state_dict
from train.loop import RUN_LOCK, TrainConfig, WriteFailed, run

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# the tiny preset with two-step windows, as the command line's `--context 2` asks for it (so
# a command-line resume matches a run started here)
TWO_STEPS = {"context": 2}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_synthetic_dataset(root / "frames", 8, seed=0, frame_size=32, max_len=8)
    write_synthetic_dataset(root / "states", 8, seed=0, frame_size=0, max_len=8)
    return {"frames": str(root / "frames"), "states": str(root / "states")}


def cfg(workdir, data, kind="frames", **kw):
    base = dict(
        workdir=str(workdir),
        data=(data[kind],),
        batch_size=2,
        steps=4,
        ckpt_every=2,
        log_every=1,
        progress=False,
        model_overrides=TWO_STEPS,
        lr=1e-3,
    )
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def runs(tmp_path_factory, data):
    """An unbroken 4-step Phase I run, and the same run "killed" after step 3 (its last
    checkpoint at step 2, its history to step 3)."""
    root = tmp_path_factory.mktemp("runs")
    full = run(cfg(root / "full", data))
    killed = run(cfg(root / "killed", data, stop_after=3))
    assert killed["last_checkpoint"] == 2 and [h["step"] for h in killed["history"]] == [1, 2, 3]
    return {"full": str(root / "full"), "killed": str(root / "killed"), "full_history": full["history"]}


def _copy(src, tmp_path, name="run"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return str(dst)


def _cli_error(main, argv) -> str:
    """The message a command line exits with (sys.exit("error: ...")): one line, no traceback."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    msg = str(exc.value.code)
    assert msg.startswith("error: ") and "\n" not in msg, msg
    return msg


def _train_cli(phase=1):
    from train.cli import main

    return lambda argv: main(phase, argv)


def _train_args(workdir, data, *extra):
    return [
        "--workdir",
        str(workdir),
        "--data",
        data,
        "--steps",
        "4",
        "--batch-size",
        "2",
        "--ckpt-every",
        "2",
        "--log-every",
        "1",
        "--lr",
        "1e-3",
        "--context",
        "2",
        "--no-progress",
        *extra,
    ]


# ------------------------------------------------------------------ two trainings in one workdir
def test_a_second_training_in_a_busy_workdir_is_refused_naming_the_first(data, tmp_path):
    """A run holds its workdir from start to end: a second one there, with other settings,
    is refused in one line naming the first (its pid and command); once the first is killed
    (its lock dies with it), the workdir is free again."""
    wd = tmp_path / "w"
    first = subprocess.Popen(
        [sys.executable, "-m", "train.phase1", *_train_args(wd, data["frames"], "--steps", "100")],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=REPO),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        holder = lambda: open(wd / RUN_LOCK).read() if (wd / RUN_LOCK).exists() else ""  # noqa: E731
        while first.poll() is None and f'"pid": {first.pid}' not in holder():  # for as long as it lives
            time.sleep(0.05)
        assert first.poll() is None, f"the first run ended before taking its workdir: {first.stderr.read()[-2000:]}"
        msg = _cli_error(_train_cli(), _train_args(wd, data["frames"], "--lr", "2e-3", "--seed", "1"))
        assert msg.startswith(f"error: --workdir {wd} is in use by another training run (pid {first.pid}")
        assert "train.phase1" in msg and "--steps 100" in msg
    finally:
        first.kill()
        first.wait()
    # the killed run's lock went with it: the workdir is free again
    with ExclusiveLock(wd / RUN_LOCK) as lock:
        assert f'"pid": {os.getpid()}' in open(wd / RUN_LOCK).read()
    assert not lock.held and open(wd / RUN_LOCK).read() == ""


# ------------------------------------------------------------------ D2, D3: what a resume may change
def test_resume_refuses_changed_hyper_parameters_naming_each_field(runs, data, tmp_path):
    wd = _copy(runs["killed"], tmp_path)
    with pytest.raises(ckpt_lib.CheckpointError, match=r"lr: 0\.002 != 0\.001; weight_decay: 0\.2 != 0\.1") as exc:
        run(cfg(wd, data, resume=True, lr=2e-3, weight_decay=0.2))
    assert "steps, epochs, log_every, ckpt_every, progress, num_workers, feature_cache may change" in str(exc.value)
    # nothing was trained or written: the checkpoint and the history are the killed run's
    assert os.listdir(os.path.join(wd, "checkpoints")) == ["2"]
    assert len(open(os.path.join(wd, "history.jsonl")).readlines()) == 3


def test_resume_with_another_batch_size_or_seed_names_the_setting(runs, data, tmp_path):
    wd = _copy(runs["killed"], tmp_path)
    with pytest.raises(ckpt_lib.CheckpointError, match=r"batch_size: 4 != 2"):
        run(cfg(wd, data, resume=True, batch_size=4))
    with pytest.raises(ckpt_lib.CheckpointError, match=r"seed: 1 != 0"):
        run(cfg(wd, data, resume=True, seed=1))
    # the command line: one line naming the setting, no traceback
    msg = _cli_error(_train_cli(), _train_args(wd, data["frames"], "--resume", "--seed", "3"))
    assert "seed: 3 != 0" in msg
    # the loader's own check names what differs too (data changed on disk under the same path)
    ds = EpisodeDataset(data["frames"])
    two = make_loader([(ds, 1.0)], context=2, image_size=0, batch_size=2, seed=0)
    four = make_loader([(ds, 1.0)], context=2, image_size=0, batch_size=4, seed=0)
    with pytest.raises(ValueError, match=r"batch_size: 4 != 2"):
        four.set_state(two.get_state())


# ------------------------------------------------------------------ D4: history after a resume
def test_resumed_history_is_the_unbroken_runs(runs, data, tmp_path):
    wd = _copy(runs["killed"], tmp_path)
    rest = run(cfg(wd, data, resume=True, ckpt_every=4))  # ckpt_every may change on resume
    assert [h["step"] for h in rest["history"]] == [3, 4]
    lines = [json.loads(line) for line in open(os.path.join(wd, "history.jsonl"))]
    assert [h["step"] for h in lines] == [1, 2, 3, 4]
    np.testing.assert_allclose(
        [h["loss"] for h in lines], [h["loss"] for h in runs["full_history"]], rtol=1e-5, atol=1e-6
    )


# ------------------------------------------------------------------ D5: an image model on state-only data
def test_image_model_on_state_only_data_is_refused_naming_both(data, tmp_path):
    with pytest.raises(ValueError, match=rf"tokenization multi\) reads image frames, but dataset {data['states']}"):
        run(cfg(tmp_path / "w", data, "states"))
    msg = _cli_error(_train_cli(), _train_args(tmp_path / "w", data["states"]))
    assert data["states"] in msg and "--tokenization state_only" in msg


# ------------------------------------------------------------------ D6: NaN and out-of-range arrays
def _episode(n=4, **kw):
    base = dict(
        task="t",
        domain="metaworld",
        state=np.zeros((n, 39), np.float32),
        action=np.zeros((n, 5), np.float32),
        reward=np.ones(n, np.float32),
        success=np.arange(n) == n - 1,
    )
    return Episode(**{**base, **kw})


def test_episodes_with_non_finite_or_out_of_range_values_are_refused(tmp_path):
    nan_action = np.zeros((4, 5), np.float32)
    nan_action[2, 3] = np.nan
    with pytest.raises(ValueError, match=r"action has 1 non-finite values \(first at step 2\)"):
        _episode(action=nan_action)
    with pytest.raises(ValueError, match="state has 156 non-finite"):
        _episode(state=np.full((4, 39), np.inf, np.float32))
    with pytest.raises(ValueError, match="reward has 1 non-finite"):
        _episode(reward=np.array([1, 1, np.nan, 1], np.float32))
    with pytest.raises(ValueError, match=r"action value 1e\+06 is outside .* \[-1, 1\]"):
        _episode(action=np.full((4, 5), 1e6, np.float32))
    # the writer re-validates an episode changed after construction: nothing reaches the disk
    ep = _episode()
    ep.action[0, 1] = np.nan
    with DatasetWriter(tmp_path / "d", fsync=False) as w, pytest.raises(ValueError, match="action has 1 non-finite"):
        w.append(ep)
    assert not os.listdir(tmp_path / "d" / "episodes")
    # Meta-World actions are clipped to the env's [-1, 1] by a documented rule, with a warning
    with pytest.warns(ActionClippedWarning, match=r"largest \|a\| 1e\+06"):
        clipped = metaworld_action(np.full((2, 4), 1e6, np.float32))
    assert np.array_equal(clipped[:, 1:], np.ones((2, 4)))


def test_episodes_with_negative_timesteps_or_past_their_horizon_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"timestep -5 \(step 1\) is negative"):
        _episode(timestep=[0, -5, 2, 3])
    with pytest.raises(ValueError, match=r"timestep 1000000 \(step 3\) is past the metaworld horizon of 500 steps"):
        _episode(timestep=[0, 1, 2, 1e6])
    with pytest.raises(ValueError, match=r"timestep 10000000000 \(step 0\) is past the maze horizon of 1000 steps"):
        _episode(domain="maze", action=np.zeros((4, 5), np.float32), timestep=np.array([1e10, 1, 2, 3]))
    _episode(timestep=[496, 497, 498, 499])  # the last steps of a full Meta-World episode
    # the writer re-validates an episode changed after construction: nothing reaches the disk
    ep = _episode()
    ep.timestep[2] = -5
    with DatasetWriter(tmp_path / "d", fsync=False) as w, pytest.raises(ValueError, match="timestep -5"):
        w.append(ep)
    assert not os.listdir(tmp_path / "d" / "episodes")


def test_reader_refuses_non_finite_arrays_written_by_other_code(tmp_path):
    root = tmp_path / "d"
    with DatasetWriter(root, fsync=False) as w:
        w.append(_episode())
    ep = _episode()
    ep.action[1, 2] = np.nan  # bypasses Episode's checks, as a file written by other code would
    meta = episodes_lib._episode_meta(ep, "jpeg", 95)
    path = root / "episodes" / "000000001.npz"
    episodes_lib._write_episode_file(path, ep, meta, "jpeg", 95, False)
    ds = EpisodeDataset(root)
    with pytest.raises(DatasetError, match=rf"{path}: action.npy holds non-finite values"):
        ds.arrays(1)
    loader = make_loader([(ds, 1.0)], context=2, image_size=0, batch_size=8, seed=0, shuffle=False)
    with pytest.raises(Exception, match="000000001.npz: action.npy holds non-finite values"):
        next(iter(loader))
    loader.close()


# ------------------------------------------------------------------ D7: flipped bytes in a checkpoint
def _flip_largest_file(item_dir: str) -> None:
    files = [os.path.join(d, f) for d, _, fs in os.walk(item_dir) for f in fs if "/d/" in os.path.join(d, f)]
    path = max(files, key=os.path.getsize)
    raw = bytearray(open(path, "rb").read())
    mid = len(raw) // 2
    raw[mid : mid + 64] = bytes(b ^ 0xFF for b in raw[mid : mid + 64])
    open(path, "wb").write(raw)


def test_a_checkpoint_with_flipped_bytes_is_named_not_loaded(runs, data, tmp_path):
    from dm_jax.agent import Agent

    wd = _copy(runs["killed"], tmp_path)
    step = os.path.join(wd, "checkpoints", "2")
    _flip_largest_file(os.path.join(step, "params"))
    # the flipped bytes either still decode (then the checksums catch them) or do not
    damaged = rf"checkpoint {step} is damaged: .*(differ from their checksum|params arrays cannot be read)"
    with pytest.raises(ckpt_lib.CheckpointError, match=damaged):
        ckpt_lib.load_params(wd)
    with pytest.raises(ckpt_lib.CheckpointError, match=rf"{step} is damaged"):
        Agent.load(wd)
    with pytest.raises(ckpt_lib.CheckpointError, match=rf"{step} is damaged"):
        run(cfg(wd, data, resume=True))
    # the optimiser state too: a resume from damaged moments is refused
    wd2 = _copy(runs["killed"], tmp_path, "run2")
    _flip_largest_file(os.path.join(wd2, "checkpoints", "2", "train"))
    with pytest.raises(
        ckpt_lib.CheckpointError, match=r"damaged: .*(train array\(s\) differ|training arrays cannot be read)"
    ):
        run(cfg(wd2, data, resume=True))


def test_a_restore_that_cannot_decode_is_damage_and_another_failure_says_so():
    e = ckpt_lib.restore_error(
        RuntimeError("Encountered error while reading array index: (slice(0, 8, 1),)"), "/w/2", "params"
    )
    assert str(e).startswith("checkpoint /w/2 is damaged: its params arrays cannot be read: Encountered")
    e = ckpt_lib.restore_error(ValueError("Requested shape (4, 8)\n does not match (8, 8)"), "/w/2", "training")
    assert str(e) == (
        "cannot restore training from /w/2 (written by an incompatible version or config?): "
        "Requested shape (4, 8) does not match (8, 8)"
    )


# ------------------------------------------------------------------ D8, D9: the evaluators
def test_evaluators_refuse_a_phase1_checkpoint_naming_the_fix(runs, capsys):
    from eval import habitat, metaworld

    p1 = runs["killed"]
    msg = _cli_error(habitat.main, ["--checkpoint", p1, "--scenes", "Convoy", "--episodes", "1", "--seeds", "1"])
    assert "is a Phase I checkpoint" in msg and f"python -m train.phase2 --init-from {p1}" in msg
    assert metaworld.main(["--checkpoint", p1, "--tasks", "reach-v3", "--seeds", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "is a Phase I checkpoint" in err and "--init-from" in err and len(err.splitlines()) == 1


def _policy_checkpoint(path, **meta):
    """An untrained Phase II policy saved with the given metadata (no training needed to test
    what the evaluators accept)."""
    import dataclasses

    import jax

    from dm_jax.agent import Agent
    from dm_jax.config import get_config
    from dm_jax.model import init_params
    from dm_jax.objectives import get_objective
    from dm_jax.prompts import build_prompt_encoder

    c, obj = get_config("tiny", tokenization="state_only"), get_objective("dualmind", 2)
    encoder = build_prompt_encoder("hashed-words", hashed_dim=c.text_prompt_dim)
    base = {"model_config": c.to_dict(), "objective": dataclasses.asdict(obj), "prompt_encoder": encoder.identity}
    Agent(c, init_params(c, jax.random.PRNGKey(0)), obj, {**base, **meta}).save(str(path))
    return str(path)


def test_evaluators_refuse_another_domains_checkpoint_naming_it(runs, data, tmp_path, capsys):
    from dm_jax import agent as agent_lib
    from eval import habitat, metaworld

    # a training run records its data's domain
    assert ckpt_lib.read_meta(runs["killed"])[0]["domains"] == ["metaworld"]
    # a maze checkpoint given to eval.metaworld: one line naming its domain and its evaluator
    maze = _policy_checkpoint(tmp_path / "maze", domains=["maze"], tasks=["Convoy"])
    assert metaworld.main(["--checkpoint", maze, "--tasks", "reach-v3", "--seeds", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "was trained on maze data, not metaworld" in err, err
    assert "python -m eval.habitat" in err
    # the shipped Meta-World checkpoint predates the record: its task names tell its domain
    shipped = metaworld.SHIPPED_CHECKPOINT
    msg = _cli_error(habitat.main, ["--checkpoint", shipped, "--scenes", "Convoy", "--episodes", "1", "--seeds", "1"])
    assert "was trained on metaworld data, not maze" in msg and "python -m eval.metaworld" in msg
    # ... or, where the names are not the envs', the datasets it names (where they still are)
    synthetic = _policy_checkpoint(tmp_path / "old", tasks=["dot-0"], train_config={"data": [data["states"]]})
    assert agent_lib.Agent.load(synthetic).domains == ("metaworld",)
    # a checkpoint that tells nothing: evaluated, with a warning saying so
    unknown = agent_lib.Agent.load(_policy_checkpoint(tmp_path / "unknown"))
    assert unknown.domains is None
    with pytest.warns(UserWarning, match="records no domain"):
        unknown.require_domain("maze")


@pytest.mark.parametrize(
    "flag, value",
    [("--seeds", "0"), ("--episodes", "0"), ("--episodes", "-1"), ("--batch", "0"), ("--video-episodes", "0")],
)
def test_eval_habitat_refuses_counts_below_one(flag, value, capsys):
    from eval import habitat

    with pytest.raises(SystemExit) as exc:
        habitat.main(["--reference", "random", flag, value])
    assert exc.value.code == 2
    assert f"argument {flag}: must be an integer >= 1, got '{value}'" in capsys.readouterr().err


# ------------------------------------------------------------------ D11: a weights file of objects
def test_npz_with_object_arrays_is_a_weight_error_naming_the_file(data, tmp_path):
    path = str(tmp_path / "objects.npz")
    np.savez(path, a=np.array([{"payload": 1}], dtype=object))
    with pytest.raises(WeightError, match=rf"{path}: not a \.npz of numeric arrays"):
        load_state_dict(path)
    text = str(tmp_path / "text.npz")
    np.savez(text, name=np.array(["abc"]))
    with pytest.raises(WeightError, match=rf"{text}: entry 'name' is not a numeric array"):
        load_state_dict(text)
    msg = _cli_error(_train_cli(), _train_args(tmp_path / "w", data["frames"], "--init-encoder", path))
    assert path in msg


# ------------------------------------------------------------------ D12: training into a full disk
def test_training_into_a_full_disk_stops_in_one_line_keeping_the_last_checkpoint(runs, data, tmp_path, monkeypatch):
    wd = _copy(runs["killed"], tmp_path)
    before = ckpt_lib.read_meta(wd)[0]["checksums"]
    real_save = ckpt_lib.ocp.CheckpointManager.save

    def full_disk(self, step, *args, **kwargs):  # what a write into a full disk leaves and raises
        os.makedirs(os.path.join(str(self.directory), f"{step}.orbax-checkpoint-tmp-1", "params"))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt_lib.ocp.CheckpointManager, "save", full_disk)
    msg = _cli_error(_train_cli(), _train_args(wd, data["frames"], "--resume"))
    assert msg.startswith(f"error: cannot write checkpoint step 4 to {wd}/checkpoints: No space left on device")
    assert "Kept: checkpoint step 2" in msg and "history.jsonl to step 4" in msg
    monkeypatch.setattr(ckpt_lib.ocp.CheckpointManager, "save", real_save)
    # what was on disk is as it was, and the step's temporary directory is gone
    assert os.listdir(os.path.join(wd, "checkpoints")) == ["2"]
    meta, _, step = ckpt_lib.read_meta(wd)
    assert step == 2 and meta["checksums"] == before
    ckpt_lib.load_params(wd)  # verifies every array against its checksum


def test_a_history_write_into_a_full_disk_stops_the_run_naming_the_file(runs, data, tmp_path, monkeypatch):
    from train import loop

    wd = _copy(runs["killed"], tmp_path)

    class FullFile:
        def __init__(self, f):
            self.f = f

        def write(self, text):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, name):
            return getattr(self.f, name)

    def open_(path, mode="r", *args, **kwargs):
        f = open(path, mode, *args, **kwargs)
        return FullFile(f) if str(path).endswith("history.jsonl") and "a" in mode else f

    monkeypatch.setattr(loop, "open", open_, raising=False)
    with pytest.raises(WriteFailed, match=rf"{wd}/history.jsonl: No space left on device; .* Kept: checkpoint step 2"):
        run(cfg(wd, data, resume=True))
    monkeypatch.undo()
    assert [json.loads(line)["step"] for line in open(os.path.join(wd, "history.jsonl"))] == [1, 2]
    assert os.listdir(os.path.join(wd, "checkpoints")) == ["2"]


FULL_DISK_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from dm_jax import checkpoint as ckpt_lib
    mgr = ckpt_lib.manager(sys.argv[1])
    rng = np.random.default_rng(0)
    ckpt_lib.save(mgr, 1, {"w": rng.random((64, 64), np.float32)}, None, {})
    try:  # 8 MB of incompressible arrays into what is left of a 4 MB filesystem
        ckpt_lib.save(mgr, 2, {f"w{i}": rng.random((256, 1024), np.float32) for i in range(8)}, None, {})
    except ckpt_lib.CheckpointWriteError as e:
        print("RESULT", e)
    mgr.close()
""")


def test_a_real_full_filesystem_gives_one_clean_checkpoint_error(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (the faked ENOSPC cases cover the logic)")
    try:
        res = subprocess.run(
            [sys.executable, "-c", FULL_DISK_SCRIPT, str(mnt / "w")],
            env=dict(os.environ, PYTHONPATH=REPO),
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        assert f"RESULT cannot write checkpoint step 2 to {mnt}/w/checkpoints: No space left on device" in res.stdout
        assert res.stderr.strip() == "", res.stderr[:3000]  # none of orbax's per-array reports
        assert sorted(os.listdir(mnt / "w" / "checkpoints")) == ["1"]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


# ------------------------------------------------------------------ D1: interrupted collections
class Killed(BaseException):
    """A SIGKILL at a chosen point: nothing after it runs, no handler sees it."""


def _dataset_files(root) -> dict[str, bytes]:
    ep_dir = os.path.join(root, "episodes")
    return {n: open(os.path.join(ep_dir, n), "rb").read() for n in sorted(os.listdir(ep_dir))}


def test_an_interrupted_metaworld_collection_resumes_to_the_unbroken_files(tmp_path, monkeypatch):
    """Killed right after push-v3's first episode file is written (before its record, and
    before any progress of push-v3 is saved), then run again: the same progress, summary,
    episode log and episode files as an uninterrupted collection, full-horizon returns
    included (the killed episode's record line is written from its file)."""
    from envs.metaworld import collect as C

    names = ["reach-v3", "push-v3"]
    quiet = dict(obs="state", batch=2, full_return_episodes=2, progress_bar=False, log=lambda *a: None)
    ref, out = str(tmp_path / "ref"), str(tmp_path / "out")
    C.collect(names, ref, 3, **quiet)
    real_append = DatasetWriter.append

    def killed_after_push(self, episode):
        eid = real_append(self, episode)
        if episode.task == "push-v3":
            raise Killed
        return eid

    monkeypatch.setattr(DatasetWriter, "append", killed_after_push)
    with pytest.raises(Killed):
        C.collect(names, out, 3, **quiet)
    assert "push-v3" not in C.load_progress(out) and len(EpisodeDataset(out)) == 4
    monkeypatch.setattr(DatasetWriter, "append", real_append)
    C.collect(names, out, 3, **quiet)
    for name in (C.PROGRESS_FILE, C.SUMMARY_FILE, C.EPISODES_LOG):  # the episode log too: every line
        assert open(os.path.join(out, name)).read() == open(os.path.join(ref, name)).read(), name
    assert _dataset_files(out) == _dataset_files(ref)
    progress = C.load_progress(out)
    assert [progress[n]["next"] for n in names] == [3, 3] and len(progress["push-v3"]["full_returns"]) == 2
    # the record is the disk's: without its progress file (or its log) a collection rebuilds it
    os.remove(os.path.join(out, C.PROGRESS_FILE))
    os.remove(os.path.join(out, C.EPISODES_LOG))
    C.collect(names, out, 3, **quiet)
    assert open(os.path.join(out, C.PROGRESS_FILE)).read() == open(os.path.join(ref, C.PROGRESS_FILE)).read()


@pytest.mark.parametrize("killed_after", [1, 3])
def test_an_interrupted_maze_collection_resumes_to_the_unbroken_files(tmp_path, monkeypatch, killed_after):
    """Killed right after its n-th episode file, then run again: the same episode files, in
    the same order (file names), as an uninterrupted collection."""
    from envs.maze import collect as M

    scenes, ref, out = ("Convoy", "Beach"), str(tmp_path / "ref"), str(tmp_path / "out")
    M.collect(ref, scenes, 3, seed=0, batch=4, progress=False)
    real_append, written = DatasetWriter.append, []

    def killed(self, episode):
        written.append(real_append(self, episode))
        if len(written) == killed_after:
            raise Killed
        return written[-1]

    monkeypatch.setattr(DatasetWriter, "append", killed)
    with pytest.raises(Killed):
        M.collect(out, scenes, 3, seed=0, batch=4, progress=False)
    monkeypatch.setattr(DatasetWriter, "append", real_append)
    assert len(EpisodeDataset(out)) == killed_after
    M.collect(out, scenes, 3, seed=0, batch=4, progress=False)
    assert _dataset_files(out) == _dataset_files(ref)


def _full_disk_after(monkeypatch, n_files: int):
    """The n-th episode file write onwards fails as a full disk would (ENOSPC mid-write)."""
    real_write, calls = episodes_lib._write_episode_file, []

    def write(path, *args, **kwargs):
        calls.append(path)
        if len(calls) > n_files:
            open(path, "wb").write(b"PK\x03\x04 half an episode")  # what a full disk leaves
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(path, *args, **kwargs)

    monkeypatch.setattr(episodes_lib, "_write_episode_file", write)
    return real_write


def test_metaworld_collection_into_a_full_disk_stops_in_one_line_and_resumes(tmp_path, monkeypatch, capsys):
    from envs.metaworld import collect as C

    ref, out = str(tmp_path / "ref"), str(tmp_path / "out")
    args = ["--tasks", "reach-v3", "--episodes", "3", "--batch", "2", "--obs", "state", "--full-return-episodes", "0"]
    assert C.main([*args, "--out", ref]) == 0
    capsys.readouterr()
    real_write = _full_disk_after(monkeypatch, 1)
    assert C.main([*args, "--out", out]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    err = err.strip().replace("\r", "\n").splitlines()[-1]  # after the progress bar
    assert err.startswith(f"error: {out}/episodes/000000001.npz: No space left on device")
    assert "Kept: the 1 episode in" in err
    assert sorted(os.listdir(os.path.join(out, "episodes"))) == ["000000000.npz"]  # no partial file left
    monkeypatch.setattr(episodes_lib, "_write_episode_file", real_write)
    assert C.main([*args, "--out", out]) == 0
    assert _dataset_files(out) == _dataset_files(ref)
    for name in (C.PROGRESS_FILE, C.SUMMARY_FILE):
        assert open(os.path.join(out, name)).read() == open(os.path.join(ref, name)).read(), name


def test_maze_collection_into_a_full_disk_stops_in_one_line_and_its_resume_reports_the_unbroken_summary(
    tmp_path, monkeypatch
):
    from envs.maze import collect as M

    scenes, ref, out = ("Convoy", "Beach"), str(tmp_path / "ref"), str(tmp_path / "out")
    uninterrupted = M.collect(ref, scenes, 3, seed=0, batch=4, progress=False)
    real_write = _full_disk_after(monkeypatch, 2)
    argv = ["--scenes", *scenes, "--episodes", "3", "--batch", "4", "--no-progress", "--out", out]
    msg = _cli_error(M.main, argv)
    assert msg.startswith(f"error: {out}/episodes/000000002.npz: No space left on device")
    assert "Kept: the 2 episodes in" in msg
    assert sorted(os.listdir(os.path.join(out, "episodes"))) == ["000000000.npz", "000000001.npz"]
    assert len(EpisodeDataset(out)) == 2
    monkeypatch.setattr(episodes_lib, "_write_episode_file", real_write)
    resumed = M.collect(out, scenes, 3, seed=0, batch=4, progress=False)
    assert resumed["scenes"] == uninterrupted["scenes"]
    assert all(v["episodes"] == 3 and v["steps"] > 0 for v in resumed["scenes"].values())


# ------------------------------------------------------------------ D10: every numeric flag of every CLI
def _argparse_refuses(main, argv, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert f"argument {flag}: must be" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--episodes", "0"),
        ("--batch", "0"),
        ("--threads", "0"),
        ("--render-procs", "-1"),
        ("--tasks-at-once", "0"),
        ("--seed", "-1"),
        ("--full-return-episodes", "-1"),
    ],
)
def test_metaworld_collector_refuses_bad_counts(flag, value, tmp_path, capsys):
    from envs.metaworld import collect as C

    _argparse_refuses(C.main, ["--out", str(tmp_path / "x"), flag, value], flag, capsys)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("flag, value", [("--episodes", "0"), ("--episodes", "-1"), ("--batch", "0"), ("--seed", "-1")])
def test_maze_collector_refuses_bad_counts_leaving_no_skeleton(flag, value, tmp_path, capsys):
    from envs.maze import collect as M

    _argparse_refuses(M.main, ["--out", str(tmp_path / "x"), flag, value], flag, capsys)
    assert not (tmp_path / "x").exists()


def test_collectors_refuse_bad_counts_as_library_calls_too(tmp_path):
    from envs.maze import collect as M
    from envs.metaworld import collect as C

    with pytest.raises(ValueError, match="episodes must be an int >= 1, got 0"):
        C.collect(["reach-v3"], str(tmp_path / "a"), 0, obs="state", progress_bar=False)
    with pytest.raises(ValueError, match="batch must be an int >= 1, got 0"):
        C.collect(["reach-v3"], str(tmp_path / "a"), 2, batch=0, obs="state", progress_bar=False)
    with pytest.raises(ValueError, match="episodes must be an integer >= 1, got -1"):
        M.collect(str(tmp_path / "b"), ("Convoy",), -1, progress=False)
    with pytest.raises(ValueError, match="batch must be an integer >= 1, got 0"):
        M.collect(str(tmp_path / "b"), ("Convoy",), 2, batch=0, progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--steps", "0"),
        ("--epochs", "0"),
        ("--batch-size", "0"),
        ("--lr", "nan"),
        ("--lr", "-1e-4"),
        ("--weight-decay", "-0.1"),
        ("--warmup-steps", "-1"),
        ("--clip-norm", "0"),
        ("--seed", "-1"),
        ("--ckpt-every", "0"),
        ("--log-every", "0"),
        ("--num-workers", "-1"),
        ("--context", "0"),
        ("--ema-tau", "0"),
        ("--data-weights", "0"),
    ],
)
def test_train_cli_refuses_bad_numbers(flag, value, tmp_path, capsys):
    from train.cli import main

    argv = ["--workdir", str(tmp_path / "w"), "--data", "d", f"{flag}={value}"]  # "-1e-4" would read as a flag
    if flag not in ("--steps", "--epochs"):
        argv += ["--steps", "1"]
    _argparse_refuses(lambda a: main(1, a), argv, flag, capsys)


def test_a_batch_larger_than_the_data_is_refused_before_any_window_is_read(data, tmp_path):
    ds = EpisodeDataset(data["frames"])
    windows = int(ds.lengths.sum())
    with pytest.raises(ValueError, match=rf"batch_size 1000000000 is larger than the {windows} windows"):
        make_loader([(ds, 1.0)], context=2, image_size=0, batch_size=10**9, seed=0)
    msg = _cli_error(_train_cli(), _train_args(tmp_path / "w", data["frames"], "--batch-size", "1000000000"))
    assert f"batch_size 1000000000 is larger than the {windows} windows" in msg and data["frames"] in msg
    assert not (tmp_path / "w" / "checkpoints").exists()
    make_loader([(ds, 1.0)], context=2, image_size=0, batch_size=windows, seed=0)  # one epoch a batch: fine


def test_train_config_refuses_bad_numbers_as_a_library_call():
    with pytest.raises(ValueError, match="ckpt_every must be an integer >= 1, got 0"):
        TrainConfig(workdir="w", data=("d",), steps=1, ckpt_every=0)
    with pytest.raises(ValueError, match="lr must be a finite number > 0, got nan"):
        TrainConfig(workdir="w", data=("d",), steps=1, lr=float("nan"))


@pytest.mark.parametrize("flag, value", [("--window", "0"), ("--tasks-per-batch", "0"), ("--lanes", "0")])
def test_eval_metaworld_refuses_bad_counts(flag, value, capsys):
    from eval import metaworld

    _argparse_refuses(metaworld.main, ["--checkpoint", "none", "--reference", "random", flag, value], flag, capsys)


@pytest.mark.parametrize("flag", ["--episodes", "--steps1", "--steps2", "--batch-size", "--eval-episodes"])
def test_demo_refuses_counts_below_one(flag, tmp_path, capsys):
    from train import demo

    _argparse_refuses(demo.main, ["--workdir", str(tmp_path / "demo"), flag, "0"], flag, capsys)
    assert not (tmp_path / "demo").exists()
