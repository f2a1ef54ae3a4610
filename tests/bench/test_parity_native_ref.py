"""The GPU parity run's native reference file (bench/metaworld_mjx_parity.py --native-only /
--native-ref): what is saved comes back, and a file made with other settings, missing a task,
or not a reference at all is refused with a message naming the field."""

import numpy as np
import pytest

from bench.metaworld_mjx_parity import load_native_ref, save_native_ref

META = dict(seeds=[0, 1], steps=500, compare_steps=50, mujoco="3.17.0")


def _ref(seed):
    r = np.random.default_rng(seed)
    return dict(
        success=r.random(2) > 0.5,
        obs=r.normal(size=(50, 2, 39)).astype(np.float32),
        reward=r.normal(size=(50, 2)).astype(np.float32),
    )


def test_round_trip(tmp_path):
    path = str(tmp_path / "ref.npz")
    refs = {"reach-v3": _ref(0), "window-close-v3": _ref(1)}
    save_native_ref(path, refs, META)
    got = load_native_ref(path, ["window-close-v3"], dict(META, compare_steps=20))  # fewer compared steps: fine
    assert list(got) == ["window-close-v3"]
    for k, v in refs["window-close-v3"].items():
        np.testing.assert_array_equal(got["window-close-v3"][k], v)
    assert not list(tmp_path.glob("*.tmp*"))  # the temporary file was moved over the target


@pytest.mark.parametrize(
    "field,value", [("seeds", [0, 1, 2]), ("steps", 300), ("mujoco", "3.3.0"), ("compare_steps", 80)]
)
def test_other_settings_refused(tmp_path, field, value):
    path = str(tmp_path / "ref.npz")
    save_native_ref(path, {"reach-v3": _ref(0)}, META)
    with pytest.raises(SystemExit, match=f"made with {field}="):
        load_native_ref(path, ["reach-v3"], dict(META, **{field: value}))


def test_missing_task_and_bad_file(tmp_path):
    path = str(tmp_path / "ref.npz")
    save_native_ref(path, {"reach-v3": _ref(0)}, META)
    with pytest.raises(SystemExit, match="no native episodes for door-open-v3"):
        load_native_ref(path, ["reach-v3", "door-open-v3"], META)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(SystemExit, match="not a readable native reference file"):
        load_native_ref(str(bad), ["reach-v3"], META)
