"""faucet-open-v3, faucet-close-v3: a faucet handle turned about a vertical axis
(SawyerFaucetOpenEnvV3, SawyerFaucetCloseEnvV3 and their scripted policies).

Their _reset_hand override only clears `reachCompleted` (used by the old "v1" reward), so
the shared hand reset serves. Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset,
then MujocoEnv.reset after mj_resetData): the faucet already sits at its variation's
position while the second run resets the hand, so the resets here move it there first
(faucet-open reads its reset observation without an mj_forward, from that data).
"""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move

HANDLE_LENGTH = 0.175
TARGET_RADIUS = 0.07
REACH_RADIUS = 0.01


class _Faucet(Task):
    xml = "sawyer_xyz/sawyer_faucet.xml"
    hand_init_pos = (0.0, 0.4, 0.2)
    hand_low = (-0.5, 0.40, -0.15)
    hand_high = (0.5, 1.0, 0.5)
    goal_low = (-0.5, 0.40, -0.15)
    goal_high = (0.5, 1.0, 0.5)
    side = 1.0  # +1: the handle turns towards +x (open), -1: towards -x (close)
    goal_site = ""
    handle_site = ""
    obj_offset = (0.0, 0.0, 0.0)  # added to obs[4:7] in the reward
    forward_after_edit = False

    def objects(self, v):
        return v.site_pos(self.handle_site) + jnp.array([0.0, 0.0, -0.01]), v.body_quat("faucetBase")

    def reset(self, sim, rv):
        xp = sim.xp
        target = rv + xp.array([self.side * HANDLE_LENGTH, 0.0, 0.125])
        sim = sim.set_body_pos("faucetBase", rv).set_site_pos(self.goal_site, target)  # first-run edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("faucetBase", rv)
        if self.forward_after_edit:
            sim = sim.forward()
        sim = sim.set_site_pos(self.goal_site, target)
        return sim, dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj = obs[4:7] + jnp.array(self.obj_offset)
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        target_to_obj = jnp.linalg.norm(obj - target)
        target_to_obj_init = jnp.linalg.norm(obj_init - target)
        in_place = R.tolerance(
            target_to_obj,
            bounds=(0, TARGET_RADIUS),
            margin=jnp.abs(target_to_obj_init - TARGET_RADIUS),
            sigmoid="long_tail",
        )
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        tcp_to_obj_init = jnp.linalg.norm(obj_init - c["init_tcp"])
        reach = R.tolerance(
            tcp_to_obj, bounds=(0, REACH_RADIUS), margin=jnp.abs(tcp_to_obj_init - REACH_RADIUS), sigmoid="gaussian"
        )
        reward = (2 * reach + 3 * in_place) * 2
        success = target_to_obj <= TARGET_RADIUS
        reward = jnp.where(success, 10.0, reward)
        return reward, dict(
            success=success,
            near_object=tcp_to_obj <= 0.01,
            grasp_success=1.0,
            grasp_reward=reach,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        faucet = obs[4:7] + jnp.array([-self.side * 0.04, 0.0, 0.03])
        to = first(
            [jnp.linalg.norm(hand[:2] - faucet[:2]) > 0.04, jnp.abs(hand[2] - faucet[2]) > 0.04],
            [faucet + jnp.array([0.0, 0.0, 0.1]), faucet],
            faucet + jnp.array([self.side * 0.1, 0.05, 0.0]),
        )
        return action(move(hand, to, p=25.0), 1.0)


@register
class FaucetOpen(_Faucet):
    name = "faucet-open-v3"
    reset_low = (-0.05, 0.8, 0.0)
    reset_high = (0.05, 0.85, 0.0)
    side = 1.0
    goal_site = "goal_open"
    handle_site = "handleStartOpen"
    obj_offset = (-0.04, 0.0, 0.03)
    forward_after_edit = False


@register
class FaucetClose(_Faucet):
    name = "faucet-close-v3"
    reset_low = (-0.1, 0.8, 0.0)
    reset_high = (0.1, 0.85, 0.0)
    side = -1.0
    goal_site = "goal_close"
    handle_site = "handleStartClose"
    obj_offset = (0.0, 0.0, 0.0)
    forward_after_edit = True  # this reset calls mj_forward after moving the faucet
