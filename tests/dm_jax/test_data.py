"""Episode format (write/read/crash safety), the Grain window loader and synthetic data."""

from __future__ import annotations

import collections
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from dm_jax.data import (
    DatasetError,
    DatasetWriter,
    Episode,
    EpisodeDataset,
    episodes,
    make_loader,
    synthetic,
    write_synthetic_dataset,
)
from dm_jax.data import loader as loader_lib

# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _episode(
    n=7,
    *,
    task="pick",
    domain="metaworld",
    frames=True,
    size=16,
    seed=0,
    prompt_text="pick it up",
    prompt_image=True,
    marker=0.0,
):
    """An episode whose state encodes (marker, step) so windows can be checked exactly."""
    rng = np.random.default_rng(seed)
    state = np.zeros((n, 39), np.float32)
    state[:, 0] = marker
    state[:, 1] = np.arange(n) + 1
    return Episode(
        task=task,
        domain=domain,
        state=state,
        action=rng.uniform(-1, 1, (n, 5)).astype(np.float32),
        reward=rng.normal(size=n).astype(np.float32),
        success=np.arange(n) == n - 1,
        frames=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) if frames else None,
        prompt_text=prompt_text,
        prompt_image=rng.integers(0, 256, (10, 12, 3), dtype=np.uint8) if prompt_image else None,
        seed=seed,
        extra={"difficulty": "easy", "geodesic": np.float32(2.5)},
    )


def _write(root, episodes, **kw):
    with DatasetWriter(root, fsync=False, **kw) as w:
        return [w.append(e) for e in episodes]


def _batches(loader, n):
    return [next(loader) for _ in range(n)]


def _assert_same_batches(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("synth"), 24, seed=3, frame_size=32)


# --------------------------------------------------------------------------------------
# episode format
# --------------------------------------------------------------------------------------


def test_round_trip_raw_is_exact(tmp_path):
    eps = [_episode(5, seed=1), _episode(3, seed=2, prompt_image=False, prompt_text=None)]
    assert _write(tmp_path, eps, image_format="raw") == [0, 1]
    ds = EpisodeDataset(tmp_path)
    assert len(ds) == 2 and ds.lengths.tolist() == [5, 3]
    for i, want in enumerate(eps):
        got = ds.episode(i)
        for f in ("state", "action", "reward", "success", "timestep", "frames"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)
            assert getattr(got, f).dtype == getattr(want, f).dtype
        assert got.state.shape == (len(want), 44)
        assert (got.task, got.domain, got.prompt_text, got.seed) == (
            want.task,
            want.domain,
            want.prompt_text,
            want.seed,
        )
        assert got.return_ == pytest.approx(want.reward.sum())
        assert got.extra == {"difficulty": "easy", "geodesic": 2.5}
    np.testing.assert_array_equal(ds.episode(0).prompt_image, eps[0].prompt_image)
    assert ds.episode(1).prompt_image is None
    # Only the requested steps, in the requested order.
    np.testing.assert_array_equal(ds.frames(0, [4, 0, 4]), eps[0].frames[[4, 0, 4]])
    meta = ds.meta(1)
    assert meta["length"] == 3 and meta["prompt_text"] is None and meta["file"] == "000000001.npz"
    assert ds.tasks == ["pick"] and ds.prompt_texts == ["pick it up"]
    assert ds.domains == ["metaworld"]
    # An episode file is a valid .npz.
    with np.load(ds.path(0)) as z:
        np.testing.assert_array_equal(z["action"], eps[0].action)


def test_round_trip_jpeg_is_close(tmp_path):
    frames = np.stack([synthetic.render(np.array([x, -x]), 64) for x in np.linspace(-1, 1, 6)])
    ep = _episode(6)
    ep.frames = frames
    _write(tmp_path, [ep], image_format="jpeg", jpeg_quality=95)
    ds = EpisodeDataset(tmp_path)
    assert ds.image_format == "jpeg" and ds.frame_size == (64, 64)
    got = ds.frames(0, range(6))
    assert got.dtype == np.uint8 and got.shape == frames.shape
    err = got.astype(float) - frames
    assert np.abs(err).mean() < 1.0 and 10 * np.log10(255**2 / np.mean(err**2)) > 35  # PSNR
    np.testing.assert_array_equal(ds.episode(0).state, ep.state)  # everything else exact


def test_episode_validation(tmp_path):
    assert _episode(4).state.shape == (4, 44)  # 39-d padded
    with pytest.raises(ValueError, match="action"):
        Episode(
            task="t",
            domain="metaworld",
            state=np.zeros((3, 44)),
            action=np.zeros((3, 4)),
            reward=np.zeros(3),
            success=np.zeros(3),
        )
    with pytest.raises(ValueError, match="domain"):
        _episode(domain="habitat")
    with pytest.raises(ValueError, match="uint8"):
        Episode(
            task="t",
            domain="maze",
            state=np.zeros((2, 44)),
            action=np.zeros((2, 5)),
            reward=np.zeros(2),
            success=np.zeros(2),
            frames=np.zeros((2, 8, 8, 3)),
        )
    _write(tmp_path, [_episode(3)])
    with DatasetWriter(tmp_path, fsync=False) as w:  # the dataset is fixed by its first episode
        with pytest.raises(ValueError, match="domain"):
            w.append(_episode(3, domain="maze"))
        with pytest.raises(ValueError, match="frames"):
            w.append(_episode(3, size=8))
        with pytest.raises(ValueError, match="frames"):
            w.append(_episode(3, frames=False))
    with pytest.raises(ValueError, match="jpeg"):
        DatasetWriter(tmp_path, image_format="raw")


def test_writer_resumes_and_counts_tasks(tmp_path):
    _write(tmp_path, [_episode(3, task="a"), _episode(4, task="b"), _episode(2, task="a")])
    with DatasetWriter(tmp_path, fsync=False) as w:
        assert w.num_episodes == 3 and w.count_by_task() == {"a": 2, "b": 1}
        assert w.append(_episode(2, task="c")) == 3
        assert w.count_by_task() == {"a": 2, "b": 1, "c": 1}
        with pytest.raises(DatasetError, match=rf"another DatasetWriter has this dataset open \(pid {os.getpid()} "):
            DatasetWriter(tmp_path)
    assert len(EpisodeDataset(tmp_path)) == 4


def test_crash_leaves_a_readable_resumable_dataset(tmp_path):
    _write(tmp_path, [_episode(3, seed=s) for s in range(3)])
    ep_dir = tmp_path / "episodes"
    # A crash mid-write: a half-written temporary file (here, a truncated real episode)...
    good = (ep_dir / "000000002.npz").read_bytes()
    (ep_dir / ".000000003.npz.tmp-4242").write_bytes(good[: len(good) // 2])
    # ...and a crash between the rename and the index line: the index misses episode 2
    # and ends in a torn line.
    lines = (tmp_path / "index.jsonl").read_text().splitlines(keepends=True)
    (tmp_path / "index.jsonl").write_text("".join(lines[:2]) + lines[2][:25])
    ds = EpisodeDataset(tmp_path)
    assert len(ds) == 3 and ds.lengths.tolist() == [3, 3, 3]
    np.testing.assert_array_equal(ds.episode(2).action, _episode(3, seed=2).action)
    # Resuming removes the leftover, repairs the index and continues the numbering.
    with DatasetWriter(tmp_path, fsync=False) as w:
        assert w.num_episodes == 3
        assert w.append(_episode(3, seed=3)) == 3
    assert not list(ep_dir.glob(".*"))
    entries = [json.loads(x) for x in (tmp_path / "index.jsonl").read_text().splitlines()]
    assert [e["file"] for e in entries] == [f"{i:09d}.npz" for i in range(4)]
    # Without any index at all, the directory is the truth.
    (tmp_path / "index.jsonl").unlink()
    assert EpisodeDataset(tmp_path).lengths.tolist() == [3, 3, 3, 3]


def test_failed_append_leaves_no_trace(tmp_path, monkeypatch):
    _write(tmp_path, [_episode(3)])
    encode, calls = episodes._encode_frame, []

    def fail_on_third_frame(frame, *args):
        calls.append(frame)
        if len(calls) == 3:
            raise RuntimeError("disk full")
        return encode(frame, *args)

    with DatasetWriter(tmp_path, fsync=False) as w:
        monkeypatch.setattr(episodes, "_encode_frame", fail_on_third_frame)
        with pytest.raises(RuntimeError, match="disk full"):
            w.append(_episode(4))
        monkeypatch.undo()
        assert w.num_episodes == 1 and not list((tmp_path / "episodes").glob(".*"))
        assert w.append(_episode(4)) == 1
    assert EpisodeDataset(tmp_path).lengths.tolist() == [3, 4]


def test_killed_writer_leaves_a_readable_resumable_dataset(tmp_path):
    # A writer SIGKILLed just before its rename: a complete temporary file, no final file,
    # and a lock held by a dead process.
    script = f"""
import os, signal, numpy as np
from dm_jax.data import DatasetWriter, Episode
w = DatasetWriter({str(tmp_path)!r}, fsync=False)
ep = lambda n: Episode(task="t", domain="maze", state=np.zeros((n, 44)), action=np.zeros((n, 5)),
                       reward=np.zeros(n), success=np.zeros(n))
w.append(ep(3))
os.replace = lambda *a: os.kill(os.getpid(), signal.SIGKILL)
w.append(ep(4))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert len(list((tmp_path / "episodes").glob(".*.tmp-*"))) == 1
    assert EpisodeDataset(tmp_path).lengths.tolist() == [3]
    with DatasetWriter(tmp_path, fsync=False) as w:  # the lock died with its process
        assert w.num_episodes == 1
    assert not list((tmp_path / "episodes").glob(".*"))


def test_stale_index_entries_are_not_trusted(tmp_path):
    _write(tmp_path, [_episode(3, seed=0), _episode(5, seed=1)])
    (tmp_path / "episodes" / "000000000.npz").unlink()  # a deleted (e.g. damaged) episode
    # Episode 1 replaced by a different episode: its size no longer matches the index.
    (tmp_path / "episodes" / "000000001.npz").unlink()
    with DatasetWriter(tmp_path / "other", fsync=False) as w:
        w.append(_episode(4, seed=9, task="other"))
    (tmp_path / "other" / "episodes" / "000000000.npz").rename(tmp_path / "episodes" / "000000001.npz")
    ds = EpisodeDataset(tmp_path)
    assert ds.lengths.tolist() == [4] and ds.tasks == ["other"]


def test_fingerprint_follows_the_episodes_not_the_index(tmp_path):
    _write(tmp_path / "d", [_episode(seed=i) for i in range(3)])
    fp = EpisodeDataset(tmp_path / "d").fingerprint()
    assert EpisodeDataset(tmp_path / "d").fingerprint() == fp
    (tmp_path / "d" / episodes.INDEX_FILE).unlink()  # metadata read from the headers instead
    assert EpisodeDataset(tmp_path / "d").fingerprint() == fp
    _write(tmp_path / "d", [_episode(seed=3)])
    grown = EpisodeDataset(tmp_path / "d").fingerprint()
    assert grown != fp
    _write(tmp_path / "e", [_episode(seed=i) for i in (0, 1, 2, 4)])  # same count, another last episode
    assert EpisodeDataset(tmp_path / "e").fingerprint() not in (fp, grown)


def test_missing_or_bad_dataset_json_names_the_file(tmp_path):
    with pytest.raises(DatasetError, match="dataset.json"):
        EpisodeDataset(tmp_path)
    _write(tmp_path, [_episode(2)])
    (tmp_path / "dataset.json").write_text("{not json")
    with pytest.raises(DatasetError, match="dataset.json"):
        EpisodeDataset(tmp_path)
    (tmp_path / "dataset.json").unlink()
    with pytest.raises(DatasetError, match="dataset.json"):
        EpisodeDataset(tmp_path)


def test_truncated_episode_is_a_dataset_error_naming_the_file(tmp_path):
    _write(tmp_path, [_episode(3, seed=s) for s in range(3)])
    path = tmp_path / "episodes" / "000000001.npz"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="000000001.npz"):
        EpisodeDataset(tmp_path)
    with pytest.raises(DatasetError, match="000000001.npz"):
        DatasetWriter(tmp_path)  # no resuming on top of a damaged episode either


def _member_offset(path, name):
    """Where a stored member's data starts: after its 30-byte local header, name and extra."""
    with zipfile.ZipFile(path) as zf:
        start = zf.getinfo(name).header_offset
    head = path.read_bytes()[start : start + 30]
    name_len, extra_len = (int.from_bytes(head[i : i + 2], "little") for i in (26, 28))
    return start + 30 + name_len + extra_len


@pytest.mark.parametrize("member", ["frames.bin", "state.npy"])
def test_corrupted_bytes_are_a_dataset_error_naming_the_file(tmp_path, member):
    _write(tmp_path, [_episode(4, seed=s) for s in range(2)], image_format="raw")
    path = tmp_path / "episodes" / "000000001.npz"
    data = bytearray(path.read_bytes())
    off = _member_offset(path, member) + 200  # same size: only the content is damaged
    data[off : off + 8] = bytes(255 - b for b in data[off : off + 8])
    path.write_bytes(bytes(data))
    ds = EpisodeDataset(tmp_path)  # structure intact: opens; the CRC check fires on read
    with pytest.raises(DatasetError, match="000000001.npz"):
        ds.episode(1)
    ds.episode(0)


def test_shape_mismatch_is_a_dataset_error_naming_the_file(tmp_path):
    _write(tmp_path, [_episode(4)])
    path = tmp_path / "episodes" / "000000000.npz"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    buf = io.BytesIO()
    np.save(buf, np.zeros((3, 44), np.float32))  # 3 rows in a 4-step episode
    members["state.npy"] = buf.getvalue()
    with zipfile.ZipFile(path, "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)
    with pytest.raises(DatasetError, match=r"000000000\.npz.*state\.npy"):
        EpisodeDataset(tmp_path)


# --------------------------------------------------------------------------------------
# loader
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def marked(tmp_path_factory):
    """Episodes of lengths 1..8 whose state says (episode, step) and whose frames are
    constant images of value 10 * episode + step, so windows can be checked exactly."""
    root = tmp_path_factory.mktemp("marked")
    eps = []
    for e, n in enumerate([1, 8, 3, 6, 2, 5, 7, 4]):
        ep = _episode(
            n, seed=e, marker=e, size=16, task=f"task{e % 3}", prompt_text=None if e % 4 == 0 else f"text{e % 2}"
        )
        ep.frames = np.broadcast_to((10 * e + np.arange(n))[:, None, None, None], (n, 16, 16, 3)).astype(np.uint8)
        eps.append(ep)
    _write(root, eps, image_format="raw")
    return EpisodeDataset(root)


def test_windows_are_left_padded_with_a_step_mask(marked):
    loader = make_loader(
        [(marked, 1.0)],
        context=6,
        image_size=8,
        batch_size=4,
        seed=0,
        augment=False,
        num_epochs=1,
        drop_remainder=False,
    )
    seen = 0
    for b in loader:
        for j in range(len(b["episode"])):
            e = int(b["episode"][j])
            end = int(b["timestep"][j, -1])
            real = min(6, end + 1)
            mask = b["step_mask"][j]
            assert mask.tolist() == [False] * (6 - real) + [True] * real
            steps = np.arange(end - real + 1, end + 1)
            np.testing.assert_array_equal(b["timestep"][j, mask], steps)
            np.testing.assert_array_equal(b["state"][j, mask, 1], steps + 1)
            assert (b["state"][j, mask, 0] == e).all()
            for key in ("state", "action", "reward", "timestep", "image"):
                assert not b[key][j, ~mask].any(), key
            np.testing.assert_array_equal(b["image"][j, mask, 3, 3, 0], 10 * e + steps)
            assert b["domain"][j] == 0
            assert loader.tasks[b["task_id"][j]] == f"task{e % 3}"
            pid = int(b["prompt_id"][j])
            assert (pid == -1) if e % 4 == 0 else loader.prompt_texts[pid] == f"text{e % 2}"
            seen += 1
    assert seen == marked.lengths.sum()
    assert b["image"].shape[1:] == (6, 8, 8, 3) and b["prompt_image"].shape[1:] == (8, 8, 3)
    assert b["image"].dtype == np.uint8 and b["step_mask"].dtype == bool
    assert b["state"].dtype == np.float32 and b["timestep"].dtype == np.int32


def test_every_step_ends_one_window_per_epoch(marked):
    n = int(marked.lengths.sum())
    loader = make_loader([(marked, 1.0)], image_size=0, batch_size=5, seed=1, num_epochs=2, drop_remainder=False)
    assert loader.steps_per_epoch == -(-n // 5) and loader.num_batches == -(-2 * n // 5)
    batches = list(loader)
    assert len(batches) == loader.num_batches
    ends = [(int(e), int(t)) for b in batches for e, t in zip(b["episode"], b["timestep"][:, -1])]
    want = sorted((e, t) for e, L in enumerate(marked.lengths) for t in range(L))
    assert sorted(ends[:n]) == want and sorted(ends[n:]) == want
    assert ends[:n] != ends[n:] and ends[:n] != want  # shuffled, differently each epoch
    assert "image" not in batches[0] and "prompt_image" not in batches[0]  # image_size=0


def test_tail_windows_score_every_step_in_context_windows(marked):
    """With tail_windows, an episode also gets the context - 1 windows that end past its last
    step (right-padded, masked): every step is then a real step of exactly `context` windows,
    its frames and states in place, the padding zero; without, the last step is in one."""
    c = 6
    kw = dict(context=c, image_size=8, batch_size=4, seed=0, augment=False, num_epochs=1, drop_remainder=False)
    counts = {}
    loader = make_loader([(marked, 1.0)], tail_windows=True, **kw)
    for b in loader:
        for j in range(len(b["episode"])):
            e, mask = int(b["episode"][j]), b["step_mask"][j]
            steps = b["timestep"][j, mask]
            assert mask.any() and np.array_equal(
                np.flatnonzero(mask), np.arange(mask.argmax(), mask.argmax() + mask.sum())
            )
            np.testing.assert_array_equal(steps, np.arange(steps[0], steps[0] + len(steps)))
            np.testing.assert_array_equal(b["state"][j, mask, 1], steps + 1)
            np.testing.assert_array_equal(b["image"][j, mask, 3, 3, 0], 10 * e + steps)
            for key in ("state", "action", "image"):
                assert not b[key][j, ~mask].any(), key
            for t in steps:
                counts[(e, int(t))] = counts.get((e, int(t)), 0) + 1
    lengths = marked.lengths
    assert sum(len(b["episode"]) for b in make_loader([(marked, 1.0)], tail_windows=True, **kw)) == int(
        lengths.sum()
    ) + (c - 1) * len(lengths)
    assert counts == {(e, t): c for e, n in enumerate(lengths) for t in range(n)}
    plain = {}
    for b in make_loader([(marked, 1.0)], **kw):
        for j in range(len(b["episode"])):
            for t in b["timestep"][j, b["step_mask"][j]]:
                key = (int(b["episode"][j]), int(t))
                plain[key] = plain.get(key, 0) + 1
    assert plain[(1, 7)] == 1 and plain[(1, 0)] == c  # episode 1 has 8 steps: its last in one window
    assert loader.get_state()["fingerprint"] != make_loader([(marked, 1.0)], **kw).get_state()["fingerprint"]


def test_same_seed_same_batches(synth):
    def first(seed):
        return _batches(make_loader([(synth, 1.0)], image_size=24, batch_size=8, seed=seed), 3)

    a, b = first(5), first(5)
    _assert_same_batches(a, b)
    assert not np.array_equal(a[0]["image"], first(6)[0]["image"])


def test_worker_processes_give_the_same_batches(synth):
    def run(workers):
        with make_loader([(synth, 1.0)], image_size=24, batch_size=8, seed=2, num_workers=workers) as loader:
            return _batches(loader, 5)

    _assert_same_batches(run(0), run(2))


def test_state_restores_the_exact_stream(synth, marked):
    def make():
        return make_loader([(synth, 2.0), (marked, 1.0)], image_size=16, batch_size=4, seed=7)

    loader = make()
    _batches(loader, 3)
    state = json.loads(json.dumps(loader.get_state()))
    want = _batches(loader, 4)
    resumed = make()
    resumed.set_state(state)
    _assert_same_batches(_batches(resumed, 4), want)
    other = make_loader([(synth, 1.0)], image_size=16, batch_size=4, seed=7)
    with pytest.raises(ValueError, match="different"):
        other.set_state(state)


def test_mixing_follows_the_weights(synth, marked):
    loader = make_loader([(synth, 3.0), (marked, 1.0)], image_size=0, batch_size=40, seed=0)
    counts = collections.Counter(int(s) for b in _batches(loader, 10) for s in b["source"])
    assert counts[0] / 400 == pytest.approx(0.75, abs=0.03)
    # Both datasets index one shared table of task names and prompt texts.
    assert loader.tasks == sorted(set(synth.tasks) | set(marked.tasks))
    assert loader.prompt_texts == sorted(set(synth.prompt_texts) | set(marked.prompt_texts))


def test_augmentation_parameters_are_in_the_spec_ranges():
    rng = np.random.default_rng(0)
    for h, w in [(224, 224), (64, 48), (30, 90)]:
        for _ in range(500):
            a = loader_lib.sample_augmentation(rng, h, w)
            assert 0 <= a.top and a.top + a.height <= h and 0 <= a.left and a.left + a.width <= w
            assert 0.8 <= a.brightness <= 1.2
            if (a.height, a.width) != (h, w) and (h, w) != (30, 90):  # not the fallback
                assert 0.78 <= a.height * a.width / (h * w) <= 1.0
                assert 3 / 4 - 0.05 <= a.width / a.height <= 4 / 3 + 0.05
    grey = np.full((2, 20, 20, 3), 100, np.uint8)
    out = loader_lib.apply_augmentation(grey, loader_lib.Augmentation(1, 2, 17, 18, 1.15), 8)
    assert out.shape == (2, 8, 8, 3) and (out == 115).all()


def test_augmentation_is_shared_by_the_frames_of_a_window(tmp_path):
    # Every frame of an episode is the same texture, so the frames of a window must stay
    # identical after augmentation, and differ from window to window.
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 200, (32, 32, 3), dtype=np.uint8)
    ep = _episode(12)
    ep.frames = np.broadcast_to(texture, (12, 32, 32, 3)).copy()
    _write(tmp_path, [ep], image_format="raw")
    ds = EpisodeDataset(tmp_path)
    b = next(make_loader([(ds, 1.0)], image_size=16, batch_size=12, seed=0, augment=True))
    plain = loader_lib.resize_frames(texture[None], 16)[0]
    distinct = set()
    for j in range(12):
        frames = b["image"][j][b["step_mask"][j]]
        assert (frames == frames[0]).all()
        distinct.add(frames[0].tobytes())
        # brightness only scales: the mean stays within the jitter range of some crop
        assert 0.7 * plain.mean() < frames[0].mean() < 1.3 * plain.mean()
    assert len(distinct) == 12 and plain.tobytes() not in distinct
    # The prompt image is only resized.
    np.testing.assert_array_equal(b["prompt_image"][0], loader_lib._resize(ep.prompt_image, 16))
    b2 = next(make_loader([(ds, 1.0)], image_size=16, batch_size=12, seed=0, augment=False))
    assert all((b2["image"][j][b2["step_mask"][j]] == plain).all() for j in range(12))


# --------------------------------------------------------------------------------------
# synthetic data
# --------------------------------------------------------------------------------------


def _digest(root):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((root / "episodes").glob("*.npz"))}


def test_synthetic_dataset_is_deterministic_and_resumable(tmp_path):
    a = write_synthetic_dataset(tmp_path / "a", 6, seed=11, frame_size=32)
    write_synthetic_dataset(tmp_path / "b", 4, seed=11, frame_size=32)
    b = write_synthetic_dataset(tmp_path / "b", 6, seed=11, frame_size=32)  # resumed
    c = write_synthetic_dataset(tmp_path / "c", 6, seed=12, frame_size=32)
    assert _digest(a.root) == _digest(b.root) != _digest(c.root)


def test_synthetic_episodes_are_learnable(synth):
    for i in range(len(synth)):
        ep = synth.episode(i)
        pos, a = ep.state[:, :2], ep.action
        assert (ep.state[:, 2:] == 0).all() and (a[:, 0] == 0).all() and (a[:, 3:] == 0).all()
        # The action moves the dot: o_{t+1} = clip(o_t + STEP * a_t) ...
        np.testing.assert_allclose(pos[1:], np.clip(pos[:-1] + synthetic.STEP * a[:-1, 1:3], -1, 1), atol=1e-6)
        # ... and so changes the frame.
        assert all(np.abs(ep.frames[t + 1].astype(int) - ep.frames[t]).sum() > 0 for t in range(len(ep) - 1))
        # Episodes end at first success; the goal is only in the prompt.
        assert not ep.success[:-1].any()
        assert ep.success[-1] or len(ep) == 20
        assert ep.prompt_text == synthetic.TASKS[ep.task][0]
        assert ep.prompt_image.shape == (32, 32, 3)


def test_state_only_synthetic_data_has_no_image_keys(tmp_path):
    ds = write_synthetic_dataset(tmp_path, 5, seed=0, frame_size=0)
    assert not ds.has_frames and ds.episode(0).frames is None
    b = next(make_loader([(ds, 1.0)], image_size=32, batch_size=4, seed=0))
    assert "image" not in b and "prompt_image" not in b and b["state"].shape == (4, 6, 44)


def test_writers_import_without_the_loader():
    """Collection (envs.metaworld.collect) writes datasets where Grain is not installed (the GPU
    machine's image): dm_jax.data imports the loader, and Grain, only when asked for."""
    import subprocess
    import sys

    code = (
        "import sys; import dm_jax.data as d; assert 'grain' not in sys.modules, 'grain imported'; "
        "assert 'dm_jax.data.loader' not in sys.modules; d.make_loader; assert 'grain' in sys.modules; "
        "from dm_jax.data import WindowLoader"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_encoded_frames_are_stored_as_given(tmp_path):
    """A writer stores frames it is given already encoded byte for byte (what an import passes
    through), after checking each one decodes to the episode's frame size."""
    src = tmp_path / "src"
    _write(src, [_episode(3)])
    blobs = EpisodeDataset(src).frame_bytes(0)
    ep = EpisodeDataset(src).episode(0)
    with DatasetWriter(tmp_path / "dst", fsync=False) as w:
        w.append(ep, encoded_frames=blobs)
        with pytest.raises(ValueError, match="2 encoded frames for 3 steps"):
            w.append(ep, encoded_frames=blobs[:2])
        with pytest.raises(ValueError, match="encoded frame 1 does not decode to 16x16x3"):
            w.append(ep, encoded_frames=[blobs[0], b"not an image", blobs[2]])
    back = EpisodeDataset(tmp_path / "dst")
    assert len(back) == 1 and back.frame_bytes(0) == blobs
    np.testing.assert_array_equal(back.episode(0).frames, ep.frames)


def test_episode_arrays_are_kept_read_only_within_the_cache_budget(tmp_path):
    from dm_jax.data import EpisodeDataset

    root = tmp_path / "s"
    write_synthetic_dataset(root, 4, seed=2, frame_size=0)
    ds = EpisodeDataset(root)
    first = ds.arrays(1)
    assert ds.arrays(1) is first and not first["state"].flags.writeable  # kept, and not to be changed
    ep = ds.episode(1, frames=False)
    ep.state[0, 0] += 1.0  # an Episode's arrays are the caller's copy
    assert np.array_equal(ds.arrays(1)["state"], EpisodeDataset(root).arrays(1)["state"])
    size = lambda i: sum(a.nbytes for a in ds.arrays(i).values())
    small = EpisodeDataset(root, array_cache_mb=max(size(0), size(1)) / 2**20)  # room for one of the two
    a0 = small.arrays(0)
    small.arrays(1)
    assert small.arrays(1) is small.arrays(1) and small.arrays(0) is not a0  # episode 0 was dropped for 1
    for i in range(4):
        np.testing.assert_array_equal(
            small.arrays(i)["action"], EpisodeDataset(root, array_cache_mb=0).arrays(i)["action"]
        )
