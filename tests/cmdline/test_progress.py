"""cmdline.progress: plain progress lines where the bar's stream is no terminal, tqdm's bar on
one, nothing when disabled; and the CLIs that share it: --no-progress and an example command
in every --help."""

import argparse
import importlib
import io
import sys

import pytest
from tqdm import tqdm

from cmdline.progress import LineProgress, add_progress_argument, progress_bar


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_lines_every_quarter_of_the_total_and_none_repeated_on_close():
    out, clock = io.StringIO(), FakeClock()
    bar = LineProgress(100, desc="episodes", stream=out, every_percent=25, every_seconds=1e9, clock=clock)
    for _ in range(10):
        clock.t += 2.0
        bar.update(10)
    bar.set_postfix(loss=0.25)
    bar.close()
    lines = out.getvalue().splitlines()
    assert [line.split(",")[0] for line in lines] == [
        "episodes: 30/100 (30%)",
        "episodes: 50/100 (50%)",
        "episodes: 80/100 (80%)",
        "episodes: 100/100 (100%)",
    ]
    assert "\r" not in out.getvalue()
    assert "5 /s" not in lines[0] and "5/s" in lines[0] and "ETA 14.0 s" in lines[0]


def test_lines_by_time_without_a_total_and_a_last_line_on_close():
    out, clock = io.StringIO(), FakeClock()
    with LineProgress(None, desc="steps", stream=out, every_seconds=60, clock=clock) as bar:
        for _ in range(5):
            clock.t += 25.0
            bar.update(3)
        bar.set_postfix_str("loss=1.0")
    lines = out.getvalue().splitlines()
    # lines at 75 s (n=9) and 125 s (n=15) since the last line, then close has nothing new
    assert [line.split(",")[0] for line in lines] == ["steps: 9", "steps: 15"]
    assert lines[-1].endswith("loss=1.0")


def test_close_prints_the_final_count_once():
    out, clock = io.StringIO(), FakeClock()
    bar = LineProgress(10, stream=out, every_percent=50, every_seconds=1e9, clock=clock)
    bar.update(7)  # 70 % crosses 50 %: one line
    bar.update(1)
    bar.close()
    bar.close()
    assert [line.split(",")[0] for line in out.getvalue().splitlines()] == ["7/10 (70%)", "8/10 (80%)"]


def test_progress_bar_is_tqdm_on_a_terminal_lines_elsewhere_and_silent_when_disabled():
    term = Terminal()
    bar = progress_bar(5, desc="x", stream=term)
    assert isinstance(bar, tqdm)
    bar.close()
    log = io.StringIO()
    bar = progress_bar(5, desc="x", stream=log)
    assert isinstance(bar, LineProgress)
    bar.update(5)
    bar.close()
    assert log.getvalue().startswith("x: 5/5 (100%)")
    quiet = io.StringIO()
    for stream in (quiet, Terminal()):
        bar = progress_bar(5, stream=stream, enabled=False)
        bar.update(5)
        bar.close()
        assert stream.getvalue() == ""


def test_bad_intervals_are_refused():
    with pytest.raises(ValueError, match="every_percent"):
        LineProgress(10, every_percent=0)


def test_add_progress_argument():
    import argparse

    ap = argparse.ArgumentParser()
    add_progress_argument(ap)
    assert ap.parse_args(["--no-progress"]).no_progress and not ap.parse_args([]).no_progress


# Every command-line entry point: (module, how its --help is asked for, the command it documents)
CLIS = [
    ("envs.maze.__main__", "main", "python -m envs.maze"),
    ("envs.maze.collect", "main", "python -m envs.maze.collect"),
    ("envs.maze.figures", "main", "python -m envs.maze.figures"),
    ("envs.metaworld.collect", "main", "python -m envs.metaworld.collect"),
    ("dm_jax.param_report", "main", "python -m dm_jax.param_report"),
    ("envs.minari_export", "main", "python -m envs.minari_export"),
    ("dm_jax.data.import_minari", "main", "python -m dm_jax.data.import_minari"),
    ("train.cli", "phase1", "python -m train.phase1"),
    ("train.cli", "phase2", "python -m train.phase2"),
    ("train.demo", "main", "python -m train.demo"),
    ("experiments.metaworld_state", "main", "python -m experiments.metaworld_state"),
    ("eval.metaworld", "main", "python -m eval.metaworld"),
    ("eval.habitat", "main", "python -m eval.habitat"),
    ("eval.prompt_use", "main", "python -m eval.prompt_use"),
    ("eval.attention", "main", "python -m eval.attention"),
    ("train.plot", "main", "python -m train.plot"),
    ("experiments.maze_nav", "main", "python -m experiments.maze_nav"),
    ("experiments.metaworld_image", "main", "python -m experiments.metaworld_image"),
    ("tools.warp_aot_cache", "main", "tools/warp_aot_cache.py"),
    ("bench.brax_ppo", "main", "python bench/brax_ppo.py"),
    ("bench.eval_wall", "main", "python bench/eval_wall.py"),
    ("bench.hlo_fusions", "main", "python bench/hlo_fusions.py"),
    ("bench.maze_render", "main", "python bench/maze_render.py"),
    ("bench.metaworld_collect", "main", "python bench/metaworld_collect.py"),
    ("bench.metaworld_expert", "main", "python bench/metaworld_expert.py"),
    ("bench.metaworld_mjx_parity", "main", "python bench/metaworld_mjx_parity.py"),
    ("bench.metaworld_render", "main", "python bench/metaworld_render.py"),
    ("bench.metaworld_solver_levers", "main", "python bench/metaworld_solver_levers.py"),
    ("bench.metaworld_step", "main", "python bench/metaworld_step.py"),
    ("bench.metaworld_warp_render", "main", "python bench/metaworld_warp_render.py"),
    ("bench.train_step", "main", "python bench/train_step.py"),
]


def example_lines(text: str, command: str) -> list[str]:
    """The lines of a help text that run `command` with arguments: the command's words, after
    nothing but an "example:" label, VAR=value settings or a python interpreter, then at least
    one more word."""
    words, out = command.split(), []
    for line in text.splitlines():
        tokens = line.split()
        for i in range(len(tokens)):
            before = tokens[:i]
            if tokens[i : i + len(words)] == words and len(tokens) > i + len(words):
                if all(t == "example:" or "=" in t or t.endswith(("python", "python3")) for t in before):
                    out.append(line)
                break
    return out


def _help(module, entry, command, monkeypatch):
    mod = importlib.import_module(module)
    monkeypatch.setattr(sys, "argv", [command.split()[-1], "--help"])
    with pytest.raises(SystemExit) as exit_:
        if entry.startswith("phase"):
            mod.main(int(entry[-1]))
        else:
            getattr(mod, entry)()
    assert exit_.value.code == 0


@pytest.mark.parametrize("module,entry,command", CLIS, ids=[f"{m}:{e}" for m, e, _ in CLIS])
def test_every_cli_help_shows_an_example_command(module, entry, command, monkeypatch, capsys):
    _help(module, entry, command, monkeypatch)
    text = capsys.readouterr().out
    assert example_lines(text, command), text


@pytest.mark.parametrize("module,entry,command", CLIS, ids=[f"{m}:{e}" for m, e, _ in CLIS])
def test_every_cli_help_prints_its_examples_unwrapped_at_80_columns(module, entry, command, monkeypatch, capsys):
    """The epilog's lines come out as written (a raw formatter), so an example command copied
    from an 80-column terminal runs: argparse's default formatter re-wraps them."""
    epilogs = []
    real = argparse.ArgumentParser.format_help

    def format_help(self):
        epilogs.append(self.epilog or "")
        return real(self)

    monkeypatch.setenv("COLUMNS", "80")
    monkeypatch.setattr(argparse.ArgumentParser, "format_help", format_help)
    _help(module, entry, command, monkeypatch)
    lines = capsys.readouterr().out.splitlines()
    (epilog,) = epilogs
    assert epilog.strip(), f"{module} has no examples epilog"
    for line in epilog.splitlines():
        assert line.rstrip() in lines, f"{line!r} is re-wrapped in:\n" + "\n".join(lines[-6:])


def test_example_lines_skip_usage_and_prose():
    text = "usage: python -m x [-h]\n`python -m x`: prose\n  python -m x --run 1\nexample: A=1 python -m x -q\n"
    assert example_lines(text, "python -m x") == ["  python -m x --run 1", "example: A=1 python -m x -q"]


def test_metaworld_collect_takes_no_progress(tmp_path, capsys):
    from envs.metaworld.collect import main

    assert main(["--out", str(tmp_path / "d"), "--tasks", "nope-v3", "--no-progress"]) == 2
    assert "nope-v3" in capsys.readouterr().err
