"""The policies eval.metaworld evaluates: the scripted experts, a uniformly random one and a
trained model (dm_jax.agent.Agent), each an eval.policy.Policy driven from the host loop over
several tasks' envs (eval/metaworld/runner.py): init(task_of_env) -> carry, act(carry, obs,
key) -> (actions float32 [N, 4], carry)."""

from __future__ import annotations

import jax
import numpy as np

from eval.policy import Policy


def _task_slices(task_of_env):
    """[(task, slice)] of consecutive runs of the same task."""
    out, start = [], 0
    for i in range(1, len(task_of_env) + 1):
        if i == len(task_of_env) or task_of_env[i] != task_of_env[start]:
            out.append((task_of_env[start], slice(start, i)))
            start = i
    return out


def expert_policy() -> Policy:
    """The scripted experts (each task's jnp expert on its own envs' observations)."""

    def init(task_of_env):
        from envs.metaworld import tasks
        from envs.metaworld.native import on_cpu

        # host observations of a few envs a task: on the CPU device, not a round trip to a GPU per task
        return [(sl, on_cpu(jax.jit(jax.vmap(tasks.make(name).expert)))) for name, sl in _task_slices(task_of_env)]

    def act(parts, obs, key):
        out = np.zeros((obs["obs"].shape[0], 4), np.float32)
        for sl, fn in parts:
            out[sl] = np.asarray(fn(obs["obs"][sl]))
        return np.clip(out, -1, 1), parts

    return Policy("expert", init, act)


def random_policy() -> Policy:
    def act(carry, obs, key):
        return np.asarray(jax.random.uniform(key, (obs["obs"].shape[0], 4), minval=-1.0, maxval=1.0)), carry

    return Policy("random", lambda task_of_env: None, act)


def model_policy(agent, *, greedy: bool = True, goal_hidden: bool = False) -> Policy:
    """A `dm_jax.agent.Agent` acting on every env of every task in one batch, each env prompted
    by its task's description. `goal_hidden`: the model sees the goal coordinates as zeros
    (Meta-World's partially observable setting; the env and the reference policies still
    see them)."""
    from envs.metaworld.task import GOAL_SLICE

    agent.require_policy()
    agent.prompt_encoder("text")  # rebuilt and checked now: a missing or changed encoder fails before any env is built

    def init(task_of_env):
        from envs.metaworld.registry import DESCRIPTIONS

        return agent.init_context(len(task_of_env)), agent.prompt_for_texts([DESCRIPTIONS[t] for t in task_of_env])

    def act(carry, obs, key):
        ctx, prompt = carry
        state = obs["proprio"]
        if goal_hidden:
            state = np.array(state, copy=True)
            state[:, GOAL_SLICE] = 0.0
        inputs = dict(state=state, timestep=obs["steps"])
        if agent.uses_images:
            inputs["image"] = obs["frames"]
        actions, ctx = agent.act(ctx, inputs, prompt, key, domain="metaworld", greedy=greedy)
        return np.asarray(actions, np.float32), (ctx, prompt)

    return Policy("model", init, act, needs_frames=agent.uses_images)
