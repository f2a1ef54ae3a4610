"""Task registry, variations and the shipped evaluation table."""

import numpy as np
import pytest

from envs.metaworld import registry, tasks
from envs.metaworld.reference import build_rand_vecs, eval_rand_vecs
from envs.metaworld.variations import eval_variations, sample_variations


def test_sets_match_metaworld():
    import metaworld.env_dict as d

    assert registry.ALL_TASKS == tuple(d.ALL_V3_ENVIRONMENTS)
    assert set(registry.ML45_TRAIN) == set(d.ML45_V3["train"])
    assert set(registry.ML45_TEST) == set(d.ML45_V3["test"])
    assert set(registry.ML10_TRAIN) == set(d.ML10_V3["train"])
    assert set(registry.ML10_TEST) == set(d.ML10_V3["test"])
    assert set(registry.MT10) == set(d.MT10_V3)
    assert set(registry.DESCRIPTIONS) == set(registry.ALL_TASKS)
    assert len(set(registry.DESCRIPTIONS.values())) == 50  # every prompt tells its task apart


def test_resolve_sets_names_and_errors():
    assert registry.resolve(["ML45-test", "reach"]) == registry.ML45_TEST + ("reach-v3",)
    assert registry.resolve("MT10 reach-v3") == registry.MT10  # duplicates dropped
    assert len(registry.resolve(["ML45"])) == 45 and len(registry.resolve(["MT50"])) == 50
    with pytest.raises(registry.UnknownTaskError, match="reach-v3"):  # lists the valid names
        registry.resolve(["reech"])
    with pytest.raises(ValueError, match="ML45"):
        tasks.make("not-a-task")


@pytest.mark.parametrize("name", ["reach-v3", "pick-place-v3"])
def test_sample_variations_deterministic_valid_in_bounds(name):
    task = tasks.make(name)
    a = sample_variations(task, 0, [0, 1, 2, 3, 4, 5, 6, 7])
    b = sample_variations(task, 0, [5, 6, 7])  # episode k does not depend on the batch
    np.testing.assert_array_equal(a[5:], b)
    c = sample_variations(task, 1, [0, 1, 2, 3, 4, 5, 6, 7])
    assert not np.allclose(a, c)
    lo, hi = np.asarray(task.reset_low), np.asarray(task.reset_high)
    assert ((a >= lo - 1e-6) & (a <= hi + 1e-6)).all()
    assert all(bool(task.valid_rand_vec(rv, np)) for rv in a)
    assert len({tuple(r) for r in a}) == 8


def test_eval_variations_are_upstreams_and_checked():
    table = eval_rand_vecs()
    assert set(table) == set(registry.ALL_TASKS)
    assert all(v.shape[0] == 50 for v in table.values())
    np.testing.assert_array_equal(eval_variations("reach-v3", [0, 3]), table["reach-v3"][[0, 3]])
    with pytest.raises(ValueError, match="0..49"):
        eval_variations("reach-v3", [50])


@pytest.mark.slow
def test_shipped_table_equals_a_fresh_mt50_build():
    fresh = build_rand_vecs(0)
    shipped = eval_rand_vecs(0)
    assert set(fresh) == set(shipped)
    for k in fresh:
        np.testing.assert_array_equal(fresh[k], shipped[k])
