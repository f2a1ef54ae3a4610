"""The `metaworld` package itself, driven the way our envs are: the reference for parity
tests, expert success rates and the speed baseline.

    ref = ReferenceEnv("pick-place-v3", rand_vec, goal_observable=True)
    obs = ref.reset(); obs, reward, info = ref.step(action)
    policy = reference_policy("pick-place-v3")            # metaworld.policies' class

Task variations for evaluation: seed k of a task is the k-th `rand_vec` that
`metaworld.MT50(seed=EVAL_BENCHMARK_SEED)` pre-draws for it (`eval_rand_vecs`). Building
the benchmark runs 2,500 resets (~30-60 s), so the seed-0 table ships with the package
(mt50_seed0_rand_vecs.npz, 100 KB; a slow test rebuilds it and compares) and other seeds
are cached under ~/.cache/dualmind_jax.
"""

from __future__ import annotations

import os
import pickle
import tempfile

import numpy as np

EVAL_BENCHMARK_SEED = 0
N_VARIATIONS = 50  # metaworld pre-draws 50 per task


def env_class(name: str):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return ALL_V3_ENVIRONMENTS[name]


def make_task(name: str, rand_vec, goal_observable: bool = True):
    import metaworld

    data = dict(
        env_cls=env_class(name), rand_vec=np.asarray(rand_vec, np.float64), partially_observable=not goal_observable
    )
    return metaworld.Task(env_name=name, data=pickle.dumps(data))


class ReferenceEnv:
    """One `metaworld` env fixed to one task variation."""

    def __init__(self, name: str, rand_vec, goal_observable: bool = True, **env_kwargs):
        self.env = env_class(name)(**env_kwargs)
        self.env.set_task(make_task(name, rand_vec, goal_observable))

    def reset(self):
        obs, _ = self.env.reset()
        return obs

    def step(self, action):
        obs, reward, _, _, info = self.env.step(np.asarray(action, np.float32))
        return obs, float(reward), info

    def close(self):
        self.env.close()


def reference_policy(name: str):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[name]()


def _cache_path(seed: int) -> str:
    root = os.environ.get("DM_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "dualmind_jax"))
    return os.path.join(root, f"metaworld_mt50_seed{seed}_rand_vecs.npz")


SHIPPED_TABLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "mt50_seed0_rand_vecs.npz")


def build_rand_vecs(seed: int) -> dict[str, np.ndarray]:
    """Runs metaworld.MT50(seed) and returns its variations per task (slow)."""
    import metaworld

    bench = metaworld.MT50(seed=seed)
    table: dict[str, list] = {}
    for task in bench.train_tasks:
        table.setdefault(task.env_name, []).append(pickle.loads(task.data)["rand_vec"])
    return {k: np.stack(v) for k, v in table.items()}


def eval_rand_vecs(seed: int = EVAL_BENCHMARK_SEED) -> dict[str, np.ndarray]:
    """task name -> float64 [50, R]: MT50(seed)'s task variations, in its order."""
    if seed == EVAL_BENCHMARK_SEED and os.path.exists(SHIPPED_TABLE):
        with np.load(SHIPPED_TABLE) as z:
            return {k: z[k] for k in z.files}
    path = _cache_path(seed)
    if os.path.exists(path):
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache is rebuilt below
    out = build_rand_vecs(seed)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp.npz")
    os.close(fd)
    np.savez(tmp, **out)
    os.replace(tmp, path)
    return out


def compare_rollout(env, rand_vec, steps: int, *, goal_observable: bool = True) -> dict:
    """Run metaworld's scripted policy in the reference env and replay its actions through
    `env` (one of our backends with num_envs=1 and stop_on_success=False).

    Returns the worst per-step differences: obs (max abs), reward (max abs), success
    mismatches (count), each info key (max abs), and the scripted policy vs our `expert`
    on our observations (max abs over actions). `env.task.expert` is jitted here.
    """
    import jax

    name = env.task.name
    ref = ReferenceEnv(name, rand_vec, goal_observable=goal_observable)
    policy = reference_policy(name)
    expert = jax.jit(env.task.expert)
    obs_ref = ref.reset()
    state = env.reset(np.asarray(rand_vec)[None])
    out = dict(
        reset_obs=float(np.abs(obs_ref - np.asarray(state.obs[0])).max()),
        obs=0.0,
        reward=0.0,
        success_mismatch=0,
        reference_successes=0,
        expert_action=0.0,
        info={},
    )
    for _ in range(steps):
        ours = np.asarray(state.obs[0], np.float64)
        a = policy.get_action(obs_ref).astype(np.float32)
        a_ours = np.asarray(expert(ours.astype(np.float32)))
        a_up = policy.get_action(ours).astype(np.float32)  # same input for both policies
        out["expert_action"] = max(out["expert_action"], float(np.abs(a_ours - a_up).max()))
        obs_ref, reward, info = ref.step(a)
        state = env.step(state, a[None])
        out["obs"] = max(out["obs"], float(np.abs(obs_ref - np.asarray(state.obs[0])).max()))
        out["reward"] = max(out["reward"], abs(reward - float(state.reward[0])))
        out["success_mismatch"] += int(bool(info["success"]) != bool(state.success[0]))
        out["reference_successes"] += int(bool(info["success"]))
        for k, v in info.items():
            if k in state.info:
                d = abs(float(v) - float(state.info[k][0]))
                out["info"][k] = max(out["info"].get(k, 0.0), d)
    ref.close()
    return out
