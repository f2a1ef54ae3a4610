"""Phase II on cached frozen features (dm_jax/feature_cache.py): the same losses as through the
encoder, the loader's batches, stale caches refused, and an interrupted build resumed."""

import dataclasses
import json
import os
import pickle
from pathlib import Path

import jax
import numpy as np
import pytest

from dm_jax import checkpoint as ckpt_lib
from dm_jax import feature_cache as fcache
from dm_jax.config import get_config
from dm_jax.data import DatasetWriter, EpisodeDataset, make_loader
from dm_jax.data.synthetic import episode_seed, make_episode
from dm_jax.model import DualMind, init_params
from train.loop import TrainConfig, run

MICRO = {"layers": 1, "encoder": {"depth": 1}}


def write_goal_image_dataset(root, n: int, seed: int = 0):
    """Synthetic dot-to-goal episodes in the maze domain: the prompt is the goal image only (as
    ImageNav's), 64x64 JPEG frames."""
    with DatasetWriter(root) as w:
        for i in range(w.num_episodes, n):
            ep = make_episode(episode_seed(seed, i), frame_size=64, max_len=10)
            w.append(dataclasses.replace(ep, domain="maze", prompt_text=None))
    return EpisodeDataset(root)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "goals"
    write_goal_image_dataset(root, 10)
    return str(root)


def tcfg(workdir, data, **kw):
    base = dict(
        workdir=str(workdir),
        data=tuple(data) if isinstance(data, (tuple, list)) else (data,),
        preset="tiny",
        model_overrides=MICRO,
        batch_size=4,
        steps=4,
        ckpt_every=4,
        log_every=1,
        progress=False,
        lr=1e-3,
        prompt_encoder="hashed-words",
    )
    base.update(kw)
    return TrainConfig(**base)


def losses(summary, key="loss"):
    return [h[key] for h in summary["history"]]


def test_cached_features_give_the_same_phase2_losses(tmp_path, dataset):
    run(tcfg(tmp_path / "p1", dataset, phase=1, steps=2, ckpt_every=2))
    p2 = dict(phase=2, init_from=str(tmp_path / "p1"))
    plain = run(tcfg(tmp_path / "plain", dataset, augment=False, use_feature_cache=False, **p2))
    # augment left on: with the cache the frames are not augmented, so the runs must agree
    cached = run(tcfg(tmp_path / "cached", dataset, feature_cache=str(tmp_path / "fc"), **p2))
    np.testing.assert_allclose(losses(cached), losses(plain), rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(losses(cached, "bc_acc"), losses(plain, "bc_acc"))
    assert losses(plain)[0] != losses(plain)[-1]  # the runs trained

    meta = ckpt_lib.read_meta(str(tmp_path / "cached"))[0]
    (root,) = meta["feature_caches"]
    assert os.path.dirname(root) == str(tmp_path / "fc") and meta["frames_augmented"] is False
    manifest = json.load(open(os.path.join(root, fcache.MANIFEST)))
    assert manifest["complete"] and manifest["dataset_episodes"] == 10
    assert len([f for f in os.listdir(os.path.join(root, "episodes")) if f.endswith(".frames.npy")]) == 10
    assert ckpt_lib.read_meta(str(tmp_path / "plain"))[0]["feature_caches"] is None

    # The cached run reads the cache (not the frames): other features there (written with their
    # checksums, as the cache's own build writes) give other losses.
    sums = fcache.read_checksums(Path(root))
    for f in os.listdir(os.path.join(root, "episodes")):
        if f.endswith(".frames.npy"):
            zeros = np.zeros_like(np.load(os.path.join(root, "episodes", f)))
            fcache.write_features(Path(root), f"episodes/{f}", zeros, sums)
    changed = run(tcfg(tmp_path / "changed", dataset, feature_cache=str(tmp_path / "fc"), **p2))
    assert abs(losses(changed)[0] - losses(plain)[0]) > 1e-4


def micro_setup(seed=0):
    cfg = get_config("tiny", **MICRO)
    model = DualMind(cfg)
    params = init_params(cfg, jax.random.PRNGKey(seed))
    return cfg, model, params


def build(root, ds, cfg, model, params, **kw):
    enc_f, enc_g = kw.pop("encoders", None) or fcache.make_encoders(model, params, batch=16)
    ident = fcache.identity(cfg, params, ds, model.dtype)
    return fcache.open_feature_cache(str(root), ds, ident, enc_f, enc_g, image_size=cfg.encoder.image_size, **kw)


@pytest.mark.parametrize("tail_windows", [False, True])
def test_loader_batches_from_the_cache_match_the_encoder(tmp_path, dataset, tail_windows):
    cfg, model, params = micro_setup()
    ds = EpisodeDataset(dataset)
    fc = build(tmp_path / "fc", ds, cfg, model, params)
    kw = dict(context=cfg.context, image_size=64, batch_size=8, seed=3, augment=False, tail_windows=tail_windows)
    plain = next(iter(make_loader([(ds, 1.0)], **kw)))
    cached = next(iter(make_loader([(ds, 1.0)], features=[fc], prompt_images=False, **kw)))
    assert set(cached) == (set(plain) - {"image", "prompt_image"}) | {"image_tokens", "goal_features"}
    for k in set(plain) & set(cached):
        np.testing.assert_array_equal(cached[k], plain[k], err_msg=k)
    assert not plain["step_mask"].all()  # some windows are padded: the padding is checked too
    if tail_windows:  # some end past their episode (right-padded)
        assert (~plain["step_mask"][:, -1]).any()
    want = model.apply({"params": params}, plain["image"], method=DualMind.image_tokens)
    np.testing.assert_allclose(cached["image_tokens"], want, rtol=1e-5, atol=1e-5)
    goal = model.apply({"params": params}, plain["prompt_image"], method=DualMind.image_features)
    np.testing.assert_allclose(cached["goal_features"], goal, rtol=1e-5, atol=1e-5)
    # Grain's worker processes get the cache pickled, without its open files
    again = pickle.loads(pickle.dumps(fc))
    np.testing.assert_array_equal(again.frames(1, 0, 3), fc.frames(1, 0, 3))
    with pytest.raises(ValueError, match="un-augmented"):
        make_loader([(ds, 1.0)], features=[fc], **dict(kw, augment=True))


def test_cache_files_are_opened_one_thread_at_a_time(tmp_path, dataset, monkeypatch):
    """The loader's threads read the cache at once; its files are opened under a lock (np.load
    parses a header with ast.literal_eval, which CPython 3.11 cannot run in two threads
    together), so no two opens overlap however many threads ask."""
    import threading
    import time as _time
    from concurrent.futures import ThreadPoolExecutor

    cfg, model, params = micro_setup()
    fc = build(tmp_path / "fc", EpisodeDataset(dataset), cfg, model, params)
    inside, most, guard, real = [0], [0], threading.Lock(), fcache._load

    def slow_load(path, shape, mmap=True):
        with guard:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        _time.sleep(0.02)  # widens the window two unguarded opens would share
        try:
            return real(path, shape, mmap)
        finally:
            with guard:
                inside[0] -= 1

    monkeypatch.setattr(fcache, "_load", slow_load)
    with ThreadPoolExecutor(8) as pool:
        out = list(pool.map(lambda e: fc.frames(e % 10, 0, 1), range(40)))
    assert most[0] == 1 and len(out) == 40
    np.testing.assert_array_equal(out[3], fc.frames(3, 0, 1))
    # ... and under the process-wide lock that the dataset's own header reads take, so a
    # cache file and an episode file are never parsed at the same time either
    monkeypatch.setattr(fcache, "_load", real)
    held, real_np_load = [], np.load
    monkeypatch.setattr(
        fcache.np, "load", lambda *a, **k: held.append(fcache.NPY_HEADER_LOCK.locked()) or real_np_load(*a, **k)
    )
    fresh = pickle.loads(pickle.dumps(fc))  # nothing open yet
    fresh.frames(0, 0, 1), fresh.goal(0)
    assert held and all(held)


def test_stale_cache_is_refused_naming_what_differs(tmp_path):
    data = tmp_path / "data"
    ds = write_goal_image_dataset(data, 3)
    cfg, model, params = micro_setup()
    build(tmp_path / "fc", ds, cfg, model, params)
    build(tmp_path / "fc", ds, cfg, model, params)  # the same run opens it again

    _, _, other = micro_setup(seed=1)
    with pytest.raises(fcache.FeatureCacheError, match=r"is stale .*params_sha256: [0-9a-f]{12}… != ") as e:
        build(tmp_path / "fc", ds, cfg, model, other)
    assert "\n" not in str(e.value) and "dataset" not in str(e.value)

    ds = write_goal_image_dataset(data, 4)  # one more episode: other data
    with pytest.raises(fcache.FeatureCacheError, match="dataset_fingerprint: .*dataset_episodes: 4 != 3") as e:
        build(tmp_path / "fc", ds, cfg, model, params)
    assert "params_sha256" not in str(e.value)

    small = write_goal_image_dataset(tmp_path / "d2", 2)
    build(tmp_path / "fc2", small, cfg, model, params)
    gelu = cfg.replace(encoder={"gelu": "tanh"})
    with pytest.raises(fcache.FeatureCacheError, match="encoder: "):
        build(tmp_path / "fc2", small, gelu, DualMind(gelu), params)


def test_interrupted_build_resumes_to_the_same_cache(tmp_path, dataset):
    cfg, model, params = micro_setup()
    ds = EpisodeDataset(dataset)
    enc_f, enc_g = fcache.make_encoders(model, params, batch=16)
    encoded = []

    def failing(images):
        if len(encoded) == 2:
            raise KeyboardInterrupt  # the build is killed in its third group of episodes
        encoded.append(len(images))
        return enc_f(images)

    with pytest.raises(KeyboardInterrupt):
        build(tmp_path / "fc", ds, cfg, model, params, encoders=(failing, enc_g), group_frames=20)
    root = tmp_path / "fc"
    assert json.load(open(root / fcache.MANIFEST))["complete"] is False
    done = sorted(f for f in os.listdir(root / "episodes") if f.endswith(".frames.npy"))
    assert 0 < len(done) < len(ds)
    # A crash mid-write leaves a temporary file; damage truncates a finished one. Neither is trusted.
    (root / "episodes" / ".000000009.frames.npy.tmp-1").write_bytes(b"\x93NUMPY half a file")
    with open(root / "episodes" / done[0], "r+b") as f:
        f.truncate(100)

    counted = []

    def counting(images):
        counted.append(len(images))
        return enc_f(images)

    with pytest.warns(fcache.FeatureCacheWarning, match=f"{done[0]} is corrupt"):
        resumed = build(tmp_path / "fc", ds, cfg, model, params, encoders=(counting, enc_g), group_frames=20)
    whole = build(tmp_path / "whole", ds, cfg, model, params)
    lengths = ds.lengths
    redone = [i for i in range(len(ds)) if f"{resumed.ids[i]}.frames.npy" not in done[1:]]
    assert sum(counted) == 1 + int(lengths[redone].sum())  # the zero frame, then only what was missing
    assert not [f for f in os.listdir(root / "episodes") if ".tmp-" in f]
    assert json.load(open(root / fcache.MANIFEST)) == json.load(open(tmp_path / "whole" / fcache.MANIFEST))
    for e in range(len(ds)):
        np.testing.assert_allclose(resumed.frames(e, 0, lengths[e] - 1), whole.frames(e, 0, lengths[e] - 1), atol=1e-6)
        np.testing.assert_allclose(resumed.goal(e), whole.goal(e), atol=1e-6)
    np.testing.assert_array_equal(resumed.pad_frame, whole.pad_frame)


def test_a_damaged_cache_file_is_recomputed_with_a_warning_naming_it(tmp_path, dataset):
    """One step of an episode's features scaled by -7 (a file still of the right shape and
    dtype): the next open finds its checksum differs, says so, and recomputes that episode
    alone; the features are the undamaged cache's again."""
    cfg, model, params = micro_setup()
    ds = EpisodeDataset(dataset)
    clean = build(tmp_path / "fc", ds, cfg, model, params)
    want = [clean.frames(e, 0, ds.lengths[e] - 1) for e in range(len(ds))]
    path = tmp_path / "fc" / "episodes" / f"{clean.ids[3]}.frames.npy"
    feats = np.load(path)
    feats[2] *= -7
    np.save(path, feats)
    counted = []

    def counting(images):
        counted.append(len(images))
        return enc_f(images)

    enc_f, enc_g = fcache.make_encoders(model, params, batch=16)
    with pytest.warns(UserWarning, match=rf"feature cache file {path} is corrupt .*recomputing it"):
        again = build(tmp_path / "fc", ds, cfg, model, params, encoders=(counting, enc_g))
    assert sum(counted) == 1 + int(ds.lengths[3])  # the zero frame, then that episode only
    for e in range(len(ds)):
        np.testing.assert_array_equal(again.frames(e, 0, ds.lengths[e] - 1), want[e])
    # damaged goal features and padding are found too
    goal = tmp_path / "fc" / "episodes" / f"{clean.ids[0]}.goal.npy"
    np.save(goal, -7 * np.load(goal))
    np.save(tmp_path / "fc" / "pad_frame.npy", -7 * np.load(tmp_path / "fc" / "pad_frame.npy"))
    with pytest.warns(UserWarning) as caught:
        again = build(tmp_path / "fc", ds, cfg, model, params)
    assert {str(goal), str(tmp_path / "fc" / "pad_frame.npy")} <= {str(w.message).split()[3] for w in caught}
    np.testing.assert_array_equal(again.goal(0), clean.goal(0))
    np.testing.assert_array_equal(again.pad_frame, clean.pad_frame)


def test_feature_cache_for_a_trained_encoder_is_refused(tmp_path, dataset):
    with pytest.raises(ValueError, match="needs a frozen image encoder .* variant il_only in phase 2 trains"):
        run(tcfg(tmp_path / "il", dataset, phase=2, variant="il_only", feature_cache=str(tmp_path / "fc")))
