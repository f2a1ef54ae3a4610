"""drawer-close-v3, drawer-open-v3: a nightstand drawer on a slide joint (SawyerDrawerCloseEnvV3,
SawyerDrawerOpenEnvV3 and their scripted policies).

Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
mj_resetData), so the model edits of the first run are already in place while the second
run resets the hand; each reset here makes those edits first.
"""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, put
from .doors import f32

# SawyerDrawerCloseEnvV3 declares _TARGET_RADIUS = 0.04 but its reward reads
# self.TARGET_RADIUS, the base class's 0.05.
TARGET_RADIUS = 0.05


class _Drawer(Task):
    xml = "sawyer_xyz/sawyer_drawer.xml"
    hand_init_pos = f32(0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.1, 0.9, 0.0)
    reset_high = (0.1, 0.9, 0.0)
    goal_low = (-0.5, 0.40, 0.05)
    goal_high = (0.5, 1.0, 0.5)


@register
class DrawerClose(_Drawer):
    name = "drawer-close-v3"
    max_dist = 0.15

    def objects(self, v):
        return v.body_pos("drawer_link") + jnp.array([0.0, -0.16, 0.05]), jnp.zeros(4)

    def reset(self, sim, rv):
        xp = sim.xp
        target = rv + xp.array([0.0, -0.16, 0.09])  # the closed drawer's handle
        sim = sim.set_body_pos("drawer", rv).set_site_pos("goal", target)  # first-run edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("drawer", rv)
        # pull the drawer out (its _set_obj_xyz keeps qvel as it is), then mj_forward
        sim = sim.set_state(put(xp, sim.qpos, 9, -self.max_dist), sim.qvel)
        obj_init = sim.view().body_pos("drawer_link") + xp.array([0.0, -0.16, 0.05])
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj_init, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj, target = obs[4:7], c["target_pos"]
        target_to_obj = jnp.linalg.norm(obj - target)
        target_to_obj_init = jnp.linalg.norm(c["obj_init_pos"] - target)
        in_place = R.tolerance(
            target_to_obj,
            bounds=(0, TARGET_RADIUS),
            margin=jnp.abs(target_to_obj_init - TARGET_RADIUS),
            sigmoid="long_tail",
        )
        reach_radius = 0.005
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        tcp_to_obj_init = jnp.linalg.norm(c["obj_init_pos"] - c["init_tcp"])
        reach = R.tolerance(
            tcp_to_obj, bounds=(0, reach_radius), margin=jnp.abs(tcp_to_obj_init - reach_radius), sigmoid="gaussian"
        )
        gripper_closed = jnp.minimum(jnp.maximum(0, act[-1]), 1)
        reach = R.hamacher_product(reach, gripper_closed)
        success = target_to_obj <= TARGET_RADIUS + 0.015
        reward = 10 * jnp.where(success, 1.0, R.hamacher_product(reach, in_place))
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
        drawer = obs[4:7] + jnp.array([0.0, 0.0, -0.02])
        beyond = hand[1] > drawer[1]  # further forward than the drawer
        to = first(
            [beyond & (hand[2] < drawer[2] + 0.23), beyond, jnp.abs(hand[2] - drawer[2]) > 0.04],
            [
                jnp.stack([hand[0], hand[1], drawer[2] + 0.5]),  # rise up quickly
                drawer + jnp.array([0.0, -0.075, 0.23]),  # over the handle's front edge
                drawer + jnp.array([0.0, -0.075, 0.0]),
            ],  # drop down to it
            drawer,
        )  # push it in
        return action(move(hand, to, p=25.0), 1.0)


@register
class DrawerOpen(_Drawer):
    name = "drawer-open-v3"
    max_dist = 0.2

    def objects(self, v):
        return v.body_pos("drawer_link") + jnp.array([0.0, -0.16, 0.0]), v.body_quat("drawer_link")

    def reset(self, sim, rv):
        xp = sim.xp
        target = rv + xp.array([0.0, -0.16 - self.max_dist, 0.09])
        sim = sim.set_body_pos("drawer", rv).set_site_pos("goal", target)  # first-run edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        # model edits only, no forward: the reset observation keeps the hand reset's data
        sim = sim.set_body_pos("drawer", rv).set_site_pos("goal", target)
        return sim, dict(target_pos=target, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        gripper, handle, target = obs[:3], obs[4:7], c["target_pos"]
        handle_error = jnp.linalg.norm(handle - target)
        opening = R.tolerance(handle_error, bounds=(0, 0.02), margin=self.max_dist, sigmoid="long_tail")
        handle_pos_init = target + jnp.array([0.0, self.max_dist, 0.0])
        # x-y error weighted up so the gripper can drop down and cage the handle
        scale = jnp.array([3.0, 3.0, 1.0])
        gripper_error = (handle - gripper) * scale
        gripper_error_init = (handle_pos_init - c["init_tcp"]) * scale
        caging = R.tolerance(
            jnp.linalg.norm(gripper_error),
            bounds=(0, 0.01),
            margin=jnp.linalg.norm(gripper_error_init),
            sigmoid="long_tail",
        )
        reward = (caging + opening) * 5.0
        return reward, dict(
            success=handle_error <= 0.03,
            near_object=jnp.linalg.norm(handle - gripper) <= 0.03,
            grasp_success=obs[3] > 0,
            grasp_reward=caging,
            in_place_reward=opening,
            obj_to_target=handle_error,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        drawer = obs[4:7] + jnp.array([0.0, 0.0, -0.02])
        far_xy = jnp.linalg.norm(hand[:2] - drawer[:2]) > 0.06
        far_z = jnp.abs(hand[2] - drawer[2]) > 0.04
        to = first(
            [far_xy, far_z], [drawer + jnp.array([0.0, 0.0, 0.3]), drawer], drawer + jnp.array([0.0, -0.06, 0.0])
        )  # pull from just behind the handle
        p = jnp.where(far_xy | far_z, 4.0, 50.0)  # more force for the pull
        return action(move(hand, to, p=p), -1.0)
