"""Batched, jitted evaluation episodes (PureJaxRL style: the whole rollout is one program).

A policy is an eval.policy.Policy: init(states, keys) -> carry and act(carry, states, keys) ->
(actions, carry), pure functions over a batch of env states. `keys` holds one PRNG key per episode (a leading
batch axis): each episode draws its random actions from its own key, so an episode's
actions do not depend on which other episodes share its batch, nor on the batch size.
`run_episodes` loops env steps in a `lax.while_loop` until every episode is done (the env
leaves done states unchanged), so one call evaluates a whole batch of episodes with no
Python in the loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from eval.policy import Policy


def episode_streams(keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-episode keys [N] -> (keys for policy.init, base keys of the steps): step t of
    episode i draws from fold_in(base[i], t), whatever the batch around it."""
    pairs = jax.vmap(jax.random.split)(keys)
    return pairs[:, 0], pairs[:, 1]


def step_keys(base: jax.Array, t) -> jax.Array:
    """Each episode's key for its step t: `t` one count for all, or one per episode."""
    return jax.vmap(jax.random.fold_in)(base, jnp.broadcast_to(t, base.shape[:1]))


def run_episodes(env, policy: Policy, states, keys):
    """Runs a batch of reset states to the end, episode i's policy randomness drawn from
    keys[i] (one key per episode); returns the final states."""
    init_keys, base = episode_streams(keys)

    def cond(c):
        return ~jnp.all(c[0].done) & (c[2] < env.max_steps)

    def body(c):
        s, carry, t = c
        actions, carry = policy.act(carry, s, step_keys(base, t))
        return jax.vmap(env.step)(s, actions), carry, t + 1

    carry = policy.init(states, init_keys)
    final, *_ = jax.lax.while_loop(cond, body, (states, carry, jnp.int32(0)))
    return final


def run_episodes_pooled(env, policy: Policy, states, keys, slots: int, metrics_fn):
    """Runs N episodes (reset `states` and their `keys`, [N] each) on `slots` env slots, each
    slot taking the next episode as soon as its own is done, and returns `metrics_fn` of every
    episode's final state, [N] each, in episode order.

    A batch run in lock step (run_episodes) keeps stepping its finished episodes until the
    longest one ends; here a slot is refilled instead, so the loop's work follows the sum of
    the episode lengths rather than the batch's longest. Episode i's steps draw from
    fold_in(base[i], t) with t its own step count, and its policy carry starts from
    policy.init of its own state, as in run_episodes: the same episodes give the same records
    whatever `slots` is."""
    n = keys.shape[0]
    slots = max(1, min(int(slots), n))
    init_keys, base = episode_streams(keys)
    carry0 = policy.init(states, init_keys)

    def take(tree, i):
        return jax.tree_util.tree_map(lambda x: x[i], tree)

    def put(new, old, mask):
        return jax.tree_util.tree_map(
            lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old
        )

    first = jnp.arange(slots)
    out = jax.tree_util.tree_map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), metrics_fn(take(states, first)))
    init = (take(states, first), take(carry0, first), first, jnp.zeros(slots, jnp.int32), jnp.ones(slots, bool))

    def cond(c):
        return jnp.any(c[0][4])

    def body(c):
        (s, carry, idx, t, active), nxt, out = c
        actions, carry = policy.act(carry, s, step_keys(base[idx], t))
        s = jax.vmap(env.step)(s, actions)
        finished = s.done & active
        target = jnp.where(finished, idx, n)  # out of range: dropped
        out = jax.tree_util.tree_map(lambda o, v: o.at[target].set(v, mode="drop"), out, metrics_fn(s))
        new = nxt + jnp.cumsum(finished) - 1  # the finished slots take the next episodes in slot order
        refill = finished & (new < n)
        src = jnp.minimum(new, n - 1)
        s, carry = put(take(states, src), s, refill), put(take(carry0, src), carry, refill)
        idx = jnp.where(refill, new, idx)
        t = jnp.where(refill, 0, t + 1)
        active = (active & ~finished) | refill
        return (s, carry, idx, t, active), nxt + refill.sum(), out

    _, _, out = jax.lax.while_loop(cond, body, (init, jnp.int32(slots), out))
    return out


# The stream of an episode's policy-init key that its decoy goal is drawn from.
DECOY_STREAM = 0x5EED


def decoy_goal_images(env, states, keys: jax.Array) -> jax.Array:
    """For each episode, the goal image of another episode of its scene and difficulty band,
    drawn from its own key: a prompt that says nothing about where this episode's goal is."""
    decoy_keys = jax.vmap(lambda k: jax.random.fold_in(k, DECOY_STREAM))(keys)
    bands = jnp.where(states.difficulty < 0, 3, states.difficulty)  # an episode given by reset_to: any band
    decoys = jax.vmap(env.reset)(decoy_keys, states.scene, bands)
    return jax.vmap(env.goal_image)(decoys)


def model_policy(agent, env, *, domain: str = "maze", greedy: bool = True, decoy_goals: bool = False) -> Policy:
    """A `dm_jax.agent.Agent` acting in the rollout, each episode prompted by its goal image
    (encoded as the agent's checkpoint records: CLIP's image tower or the model's own).

    With `decoy_goals`, each episode is prompted instead by the goal image of another episode
    of the same scene and band (decoy_goal_images) while success is still measured at its own
    goal: a policy that reads its prompt does worse so, one that ignores it does the same."""
    agent.require_policy()
    agent.prompt_encoder("image")  # rebuilt and checked now: a missing or changed CLIP file fails before any rollout

    def init(states, keys):
        goals = decoy_goal_images(env, states, keys) if decoy_goals else jax.vmap(env.goal_image)(states)
        return agent.init_context(states.done.shape[0]), agent.prompt_for_goal_images(goals)

    def step(carry, states, keys):
        ctx, prompt = carry
        obs = dict(image=states.obs, state=states.proprio, timestep=states.steps)
        # one key per episode: agent.act samples each row from its own key
        actions, ctx = agent.act(ctx, obs, prompt, keys, domain=domain, greedy=greedy)
        return actions, (ctx, prompt)

    return Policy("model (decoy goals)" if decoy_goals else "model", init, step)


def expert_policy(env, expert_fn) -> Policy:
    return Policy("expert", lambda s, r: (), lambda c, s, r: (jax.vmap(lambda x: expert_fn(env, x))(s), c))


def random_policy(num_actions: int) -> Policy:
    def step(c, s, keys):
        return jax.vmap(lambda k: jax.random.randint(k, (), 0, num_actions, jnp.int32))(keys), c

    return Policy("random", lambda s, r: (), step)


def record_episodes(env, policy: Policy, states, keys, max_steps: int | None = None):
    """Frames of a (small) batch of episodes, for a video: uint8 [T, N, H, W, 3] and the
    number of real steps of each episode. Steps one jitted transition at a time until every
    episode is done, so only the frames that exist are kept. `keys` (one per episode) are
    used as run_episodes uses them: the same keys give the same episodes."""
    import numpy as np

    init_keys, base = episode_streams(keys)

    @jax.jit
    def step(s, carry, t):
        actions, carry = policy.act(carry, s, step_keys(base, t))
        return jax.vmap(env.step)(s, actions), carry

    carry = policy.init(states, init_keys)
    frames, lengths = [np.asarray(states.obs)], np.zeros(states.done.shape[0], int)
    for t in range(max_steps or env.max_steps):
        if bool(states.done.all()):
            break
        lengths += ~np.asarray(states.done)
        states, carry = step(states, carry, jnp.int32(t))
        frames.append(np.asarray(states.obs))
    return np.stack(frames), lengths


def write_gif(path: str, frames, goals, lengths, fps: int = 8) -> None:
    """One GIF: each row an episode, [observation | goal image]; finished episodes hold
    their last frame."""
    import numpy as np
    from PIL import Image

    rows = []
    for i in range(frames.shape[1]):
        ep = frames[: lengths[i] + 1, i]
        ep = np.concatenate([ep, np.repeat(ep[-1:], frames.shape[0] - len(ep), 0)])
        rows.append(np.concatenate([ep, np.broadcast_to(goals[i], ep.shape)], axis=2))
    video = np.concatenate(rows, axis=1)  # [T, N*H, 2W, 3]
    images = [Image.fromarray(f) for f in video]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
