"""The device loader: its batches are the host loader's windows (after prepare_batch), its
augmentation resamples as OpenCV does, it resumes exactly, and a training run on it resumes
to the same losses."""

import dataclasses

import jax
import numpy as np
import pytest

from dm_jax.batches import prepare_batch
from dm_jax.config import get_config
from dm_jax.data import EpisodeDataset, make_loader, write_synthetic_dataset
from dm_jax.data.device_loader import DeviceWindowLoader, resample, resize_matrix, sample_crop
from dm_jax.data.loader import Augmentation, apply_augmentation, resize_frames
from dm_jax.objectives import get_objective
from dm_jax.prompts import TextPromptTable
from train.loop import TrainConfig, run

MICRO = {"layers": 1, "encoder": {"depth": 1}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "synthetic"
    write_synthetic_dataset(root, 12, seed=5, frame_size=32, max_len=9)
    return EpisodeDataset(root)


def _host_windows(ds, windows, *, context, image_size, tail_windows=False):
    """The host loader's samples of the given window indices (unshuffled, one per batch)."""
    host = make_loader(
        [(ds, 1.0)],
        context=context,
        image_size=image_size,
        batch_size=1,
        seed=0,
        shuffle=False,
        augment=False,
        num_epochs=1,
        tail_windows=tail_windows,
    )
    samples = [host._batches[int(w)] for w in windows]
    return {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}, host.prompt_texts


@pytest.mark.parametrize("image_size,tail", [(16, False), (32, True), (48, False)])
def test_batches_are_the_host_loaders_windows(dataset, image_size, tail):
    """Shrinking (pixel area), same size and enlarging (bilinear), with and without tail windows."""
    cfg, obj = get_config("tiny"), get_objective("dualmind", 2)
    dev = DeviceWindowLoader(
        dataset, context=4, image_size=image_size, batch_size=8, seed=1, augment=False, tail_windows=tail
    )
    table = TextPromptTable(dev.prompt_texts, 384, "hashed-words")
    dev.set_text_table(table)
    for b in range(3):
        windows = np.asarray(dev.windows(b))
        host, texts = _host_windows(dataset, windows, context=4, image_size=image_size, tail_windows=tail)
        assert texts == dev.prompt_texts
        want = prepare_batch(host, obj, cfg, table)
        got = jax.device_get(next(dev))
        assert sorted(got) == sorted(want)
        for k in want:
            if k == "image":
                diff = np.abs(got[k].astype(int) - want[k].astype(int))
                # OpenCV's bilinear weights are 11-bit fixed point: a level apart at some pixels
                assert diff.max() <= 1 and (diff > 0).mean() < 0.2, k
            else:
                np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-6, err_msg=k)
    assert dev.steps_per_epoch == dev.num_windows // 8


def test_an_epoch_visits_every_window_once_and_epochs_differ(dataset):
    dev = DeviceWindowLoader(dataset, context=3, image_size=0, batch_size=5, seed=2)
    spe = dev.steps_per_epoch
    first = np.concatenate([np.asarray(dev.windows(b)) for b in range(spe)])
    second = np.concatenate([np.asarray(dev.windows(b)) for b in range(spe, 2 * spe)])
    assert len(set(first.tolist())) == len(first) == spe * 5
    assert first.max() < dev.num_windows and not np.array_equal(first, second)
    other = DeviceWindowLoader(dataset, context=3, image_size=0, batch_size=5, seed=3)
    assert not np.array_equal(np.asarray(other.windows(0)), first[:5])


def test_augmentation_resamples_as_opencv():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    for top, left, h, w, bright, s in [(3, 5, 24, 31, 1.13, 32), (0, 0, 30, 40, 0.85, 16), (6, 2, 20, 37, 1.0, 48)]:
        want = apply_augmentation(frames, Augmentation(top, left, h, w, bright), s)
        rows = resize_matrix(30, np.int32(top), np.int32(h), s)
        cols = resize_matrix(40, np.int32(left), np.int32(w), s)
        got = np.asarray(resample(frames, rows, cols, np.float32(bright)))
        diff = np.abs(got.astype(int) - want.astype(int))
        # a level apart before the brightness factor (OpenCV's fixed point) is up to two after it
        assert diff.max() <= 2 and diff.mean() < 0.2, (top, left, h, w, s)
    plain = resize_frames(frames, 16)
    rows, cols = resize_matrix(30, np.int32(0), np.int32(30), 16), resize_matrix(40, np.int32(0), np.int32(40), 16)
    got = resample(frames, rows, cols, 1.0)
    assert np.abs(np.asarray(got).astype(int) - plain.astype(int)).max() <= 1


def test_crops_follow_random_resized_crop():
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    top, left, h, w, bright = (np.asarray(a) for a in jax.vmap(lambda k: sample_crop(k, 60, 80))(keys))
    area = h * w / (60 * 80)
    assert (top >= 0).all() and (left >= 0).all() and (top + h <= 60).all() and (left + w <= 80).all()
    assert area.min() > 0.78 and area.max() <= 1.0 and len(set(zip(top, left, h, w))) > 300
    assert (w / h).min() > 0.74 and (w / h).max() < 1.35
    assert 0.8 <= bright.min() and bright.max() <= 1.2 and bright.std() > 0.05


def test_augmented_batches_are_deterministic_and_resume(dataset):
    make = lambda seed=4: DeviceWindowLoader(dataset, context=3, image_size=24, batch_size=4, seed=seed)
    a = make()
    seq = [jax.device_get(next(a)) for _ in range(4)]
    b = make()
    next(b)
    state = b.get_state()
    c = make()
    c.set_state(state)
    for want in seq[1:]:
        got = jax.device_get(next(c))
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert not np.array_equal(seq[0]["image"], seq[1]["image"])
    other = DeviceWindowLoader(dataset, context=3, image_size=16, batch_size=4, seed=4)
    with pytest.raises(ValueError, match="image_size: 16 != 24"):
        other.set_state(state)


def test_bad_sizes_and_unsupported_uses_are_refused(dataset, tmp_path):
    with pytest.raises(ValueError, match="batch_size=0"):
        DeviceWindowLoader(dataset, context=3, image_size=0, batch_size=0, seed=0)
    with pytest.raises(ValueError, match="make no batch of 100000"):
        DeviceWindowLoader(dataset, context=3, image_size=0, batch_size=100000, seed=0)
    with pytest.raises(ValueError, match="loader must be one of host, device"):
        TrainConfig(workdir=str(tmp_path), data=(str(dataset.root),), loader="gpu")
    two = TrainConfig(
        workdir=str(tmp_path / "w"), data=(str(dataset.root),) * 2, loader="device", steps=1, progress=False
    )
    with pytest.raises(ValueError, match="one dataset on one device"):
        run(two)


def test_training_on_the_device_loader_resumes_exactly(tmp_path, dataset):
    def cfg(workdir, **kw):
        return TrainConfig(
            workdir=str(tmp_path / workdir),
            data=(str(dataset.root),),
            loader="device",
            preset="tiny",
            model_overrides={**MICRO, "encoder": {"depth": 1, "image_size": 32}},
            batch_size=4,
            steps=6,
            ckpt_every=3,
            log_every=1,
            progress=False,
            lr=1e-3,
            **kw,
        )

    full = run(cfg("full"))
    part = run(cfg("killed", stop_after=4))
    assert part["last_checkpoint"] == 3
    rest = run(cfg("killed", resume=True))
    losses = lambda s: [h["loss"] for h in s["history"]]
    np.testing.assert_allclose(losses(rest), losses(full)[3:], rtol=1e-5, atol=1e-6)
    assert len(set(losses(full))) == 6
    # resuming the same workdir with the host loader would change the batch sequence: refused by name
    with pytest.raises(Exception, match="loader"):
        run(dataclasses.replace(cfg("killed", resume=True), loader="host", steps=8))


def test_feature_cache_batches_are_the_host_loaders(tmp_path, dataset):
    """Phase II on cached features: image tokens (the pad frame's outside the episode) and goal features."""
    from dm_jax import feature_cache as fcache
    from dm_jax.model import DualMind, init_params

    cfg = get_config("tiny", **MICRO).replace(encoder={"image_size": 32})
    model = DualMind(cfg)
    params = init_params(cfg, jax.random.PRNGKey(0))
    enc_f, enc_g = fcache.make_encoders(model, params, batch=16)
    ident = fcache.identity(cfg, params, dataset, model.dtype)
    fc = fcache.open_feature_cache(str(tmp_path / "fc"), dataset, ident, enc_f, enc_g, image_size=32)
    obj = get_objective("dualmind", 2)
    dev = DeviceWindowLoader(dataset, context=4, image_size=32, batch_size=6, seed=0, augment=False, feature_cache=fc)
    table = TextPromptTable(dev.prompt_texts, 384, "hashed-words")
    dev.set_text_table(table)
    host = make_loader(
        [(dataset, 1.0)],
        context=4,
        image_size=32,
        batch_size=1,
        seed=0,
        shuffle=False,
        augment=False,
        features=[fc],
        prompt_images=False,
    )
    for b in range(2):
        windows = np.asarray(dev.windows(b))
        samples = [host._batches[int(w)] for w in windows]
        want = prepare_batch({k: np.concatenate([s[k] for s in samples]) for k in samples[0]}, obj, cfg, table)
        got = jax.device_get(next(dev))
        assert sorted(got) == sorted(want) and "image_tokens" in got and "image" not in got
        assert not got["step_mask"].all()  # some windows start before their episode: the pad frame's tokens
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-6, err_msg=k)


def test_the_dataset_is_an_argument_of_the_batch_function_not_a_constant(tmp_path):
    """A dataset captured by the trace would be embedded in the program (15 GB for ML45's
    frames): the lowered batch function is the same size whatever the dataset's."""
    sizes = []
    for n in (4, 16):
        ds = write_synthetic_dataset(tmp_path / f"d{n}", n, seed=1, frame_size=32, max_len=9)
        dev = DeviceWindowLoader(ds, context=3, image_size=16, batch_size=4, seed=0)
        sizes.append(len(dev._batch_fn.lower(dev._data, jax.numpy.int32(0), None).as_text()))
    assert abs(sizes[1] - sizes[0]) < 2000, sizes
