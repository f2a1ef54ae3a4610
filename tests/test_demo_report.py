"""The quick-start demo prints its result beside the full navigation study's DualMind."""

import json

import pytest

from train.demo import STUDY_EVAL, beside_the_study, study_eval_for


def _row(policy, scene, sr, spl, episodes):
    return dict(policy=policy, scene=scene, difficulty=scene, success=sr, spl=spl, episodes=episodes)


def test_the_demo_is_printed_beside_the_study_with_the_gap(tmp_path):
    study = tmp_path / "dualmind_eval.json"
    study.write_text(
        json.dumps(
            dict(
                rows=[_row("model", "Convoy", 0.5, 0.4, 100), _row("model", "overall", 0.25, 0.125, 1200)],
                config=dict(preset="tiny", batch_size=16, data=["maze"]),
                budget=dict(total_steps=3000),
            )
        )
    )
    demo = [_row("expert", "overall", 1.0, 1.0, 96), _row("model", "overall", 0.125, 0.0625, 96)]
    table = beside_the_study(demo, str(study), "this demo (300 + 2000 steps)")
    lines = table.splitlines()
    assert lines[2] == "| this demo (300 + 2000 steps) | 96 | 0.125 | 0.062 |"
    assert "| 1200 | 0.250 | 0.125 |" in lines[3] and "tiny preset, 3000 steps at batch 16, maze data" in lines[3]
    assert lines[4] == "| demo minus study | | -0.125 | -0.062 |"


def test_without_the_studys_results_it_says_where_they_would_be(tmp_path):
    out = beside_the_study([_row("model", "overall", 0.1, 0.1, 8)], str(tmp_path / "missing.json"))
    assert "missing.json" in out and "experiments.maze_nav" in out
    with pytest.raises(ValueError, match="overall model row"):
        beside_the_study([_row("expert", "overall", 1.0, 1.0, 8)], str(tmp_path / "missing.json"))


def test_the_shipped_study_result_is_the_one_compared_against():
    rows = json.load(open(STUDY_EVAL))["rows"]
    assert any(r["policy"] == "model" and r["scene"] == "overall" for r in rows)


def test_the_demo_is_compared_with_the_study_run_trained_as_it_is():
    """The default demo (the goal image alone) against the study's ImageNav run, --pointgoal
    against its pointgoal run: the shipped files record the sensors."""
    with_sensor, image_only = json.load(open(study_eval_for(True))), json.load(open(study_eval_for(False)))
    assert with_sensor["state_sensors"] == ["pointgoal"] and with_sensor["training"] == "dualmind_pointgoal"
    assert image_only.get("state_sensors", []) == [] and image_only["training"] == "dualmind"


def test_the_default_demo_reads_the_goal_image_alone(monkeypatch, tmp_path):
    """No flags: ImageNav proper (no pointgoal sensor); --pointgoal adds the sensor. The
    collection is the first thing the demo does, so stopping there shows what it chose."""
    from train import demo

    seen = []

    def stop(path, scenes, episodes, **kw):
        seen.append((path, kw["pointgoal"]))
        raise SystemExit(0)

    monkeypatch.setattr(demo, "collect", stop)
    for argv, pointgoal, sub in (([], False, "imagenav"), (["--pointgoal"], True, "pointgoal")):
        with pytest.raises(SystemExit):
            demo.main(["--workdir", str(tmp_path), "--no-progress", *argv])
        assert seen[-1] == (str(tmp_path / sub / "data"), pointgoal)
