"""bench/brax_ppo.py on the CPU: brax's PPO builds its training program on the maze's brax env
(the env, brax's wrappers, the networks and one training epoch are traced and compiled); the
GPU runs train it (docs/ecosystem.md)."""

from bench.brax_ppo import run


def test_ppo_builds_on_the_maze():
    row = run("maze", trace=True)
    assert row["trace"] and row["settings"]["num_timesteps"] == 0
    assert row["params"] > 0 and row["params_finite"]
