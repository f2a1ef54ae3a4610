"""bench/train_step.py's multi-device report: scaling efficiency and the loss check
that N devices follow the 1-device loss curve at the same global batch."""

import json
import os
import subprocess
import sys

import pytest

from bench.train_step import compare_losses, scaling

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _row(phase, devices, batch, sps):
    return dict(phase=phase, devices=devices, batch=batch, samples_per_s=sps, mfu=None)


def test_scaling_divides_by_n_times_the_one_device_row_of_the_same_per_device_batch():
    rows = [
        _row(1, 1, 16, 100.0),
        _row(1, 1, 128, 120.0),
        _row(1, 2, 32, 190.0),
        _row(1, 8, 1024, 864.0),
        _row(2, 1, 16, 500.0),
        _row(2, 2, 32, 1000.0),
        _row(2, 4, 8, 50.0),
    ]  # (2, 4, 8): no 1-device b2 row
    out = {(r["phase"], r["devices"], r["batch_per_device"]): r["efficiency"] for r in scaling(rows)}
    assert out == pytest.approx({(1, 2, 16): 0.95, (1, 8, 128): 0.9, (2, 2, 16): 1.0})


def test_compare_losses_flags_a_curve_that_drifts():
    ref = [5.0, 4.5, 4.0]
    ok = compare_losses({1: ref, 2: [5.0, 4.5, 4.0 * (1 + 5e-3)]}, rtol=1e-2)
    assert ok["match"] and ok["max_rel_gap"]["2"] == pytest.approx(5e-3)
    bad = compare_losses({1: ref, 2: ref, 8: [5.0, 4.6, 4.0]}, rtol=1e-2)
    assert not bad["match"] and bad["max_rel_gap"]["2"] == 0.0


def _bench(tmp_path, *args):
    env = dict(
        os.environ,
        PYTHONPATH=REPO,
        XLA_FLAGS="--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false",
    )
    out = tmp_path / "rows.json"
    res = subprocess.run(
        [sys.executable, "bench/train_step.py", "--preset", "tiny", "--phase", "2", "--out", str(out), *args],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    return res, out


@pytest.mark.slow
def test_two_host_devices_follow_the_one_device_loss_curve(tmp_path):
    res, out = _bench(
        tmp_path, "--batch", "2", "--steps", "1", "--devices", "1", "2", "--loss-steps", "2", "--loss-batch", "2"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(out.read_text())
    assert [(r["devices"], r["batch"]) for r in got["rows"]] == [(1, 2), (2, 4)]
    (eff,) = got["scaling"]
    assert eff["efficiency"] == pytest.approx(got["rows"][1]["samples_per_s"] / (2 * got["rows"][0]["samples_per_s"]))
    check = got["loss_check"]["2"]
    assert check["match"] and check["global_batch"] == 2 and len(check["curves"]["1"]) == 2
    assert check["curves"]["1"][0] != check["curves"]["1"][1]  # the updates did move the loss
    assert check["max_rel_gap"]["2"] < 1e-4


def test_bad_device_counts_and_loss_batches_are_named(tmp_path):
    res, _ = _bench(tmp_path, "--devices", "1", "4")
    assert res.returncode == 2 and "--devices [1, 4]" in res.stderr and "2 cpu device(s)" in res.stderr
    res, _ = _bench(tmp_path, "--devices", "1", "2", "--loss-steps", "2", "--loss-batch", "3")
    assert res.returncode == 2 and "--loss-batch 3 does not split evenly over [2] devices" in res.stderr
    res, _ = _bench(tmp_path, "--devices", "2", "--loss-steps", "2", "--loss-batch", "2")
    assert res.returncode == 2 and "put 1 in --devices" in res.stderr
