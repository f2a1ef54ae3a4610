"""bench/brax_ppo.py on the CPU: brax's PPO builds its training program on the maze's brax env
(the env, brax's wrappers, the networks and the training epoch) and takes one update; the GPU
runs train for longer (docs/ecosystem.md)."""

from bench.brax_ppo import run


def test_ppo_takes_an_update_on_the_maze():
    row = run("maze", smoke=True)
    assert row["smoke"] and row["trained_env_steps"] == 40
    assert row["params"] > 0 and row["params_finite"]
    assert row["policy_change"] > 0
