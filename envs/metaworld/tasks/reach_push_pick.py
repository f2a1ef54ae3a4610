"""reach-v3, push-v3, pick-place-v3: one puck, one goal (SawyerReachEnvV3,
SawyerPushEnvV3, SawyerPickPlaceEnvV3 and their scripted policies)."""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, place_puck

TARGET_RADIUS = 0.05


def reach_reward(v, c, hand_init_pos):
    """reach / reach-wall: 10 x a long-tail tolerance of the tool-to-target distance, its
    margin the hand start's distance. Returns (reward, tcp_to_target, in_place)."""
    target = c["target_pos"]
    tcp_to_target = jnp.linalg.norm(v.tcp_center - target)
    margin = jnp.linalg.norm(jnp.asarray(hand_init_pos) - target)
    in_place = R.tolerance(tcp_to_target, bounds=(0, TARGET_RADIUS), margin=margin, sigmoid="long_tail")
    return 10 * in_place, tcp_to_target, in_place


class _PuckTask(Task):
    xml = ""
    hand_init_pos = (0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    touch_geoms = ("objGeom",)

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the puck and the goal are closer than 15 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.15

    def objects(self, v):
        return v.body_pos("obj"), self.geom_quat(v, "objGeom")


@register
class Reach(_PuckTask):
    name = "reach-v3"
    xml = "sawyer_xyz/sawyer_reach_v3.xml"
    reset_low = (-0.1, 0.6, 0.02, -0.1, 0.8, 0.05)
    reset_high = (0.1, 0.7, 0.02, 0.1, 0.9, 0.3)
    goal_low = (-0.1, 0.8, 0.05)
    goal_high = (0.1, 0.9, 0.3)

    def reset(self, sim, rv):
        return place_puck(sim, self.hand_init_pos, rv)

    def evaluate(self, v, c, obs, act):
        reward, tcp_to_target, in_place = reach_reward(v, c, self.hand_init_pos)
        return reward, dict(
            success=tcp_to_target <= 0.05,
            near_object=tcp_to_target,
            grasp_success=1.0,
            grasp_reward=tcp_to_target,
            in_place_reward=in_place,
            obj_to_target=tcp_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        return action(move(obs[:3], obs[-3:], p=5.0), 0.0)


@register
class Push(_PuckTask):
    name = "push-v3"
    xml = "sawyer_xyz/sawyer_push_v3.xml"
    reset_low = (-0.1, 0.6, 0.02, -0.1, 0.8, 0.01)
    reset_high = (0.1, 0.7, 0.02, 0.1, 0.9, 0.02)
    goal_low = (-0.1, 0.8, 0.01)
    goal_high = (0.1, 0.9, 0.02)

    def reset(self, sim, rv):
        # fix_extreme_obj_pos keeps the puck's resting height
        return place_puck(sim, self.hand_init_pos, rv, resting_z=lambda v: v.body_pos("obj")[2])

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        target_to_obj = jnp.linalg.norm(obj - target)
        in_place = R.tolerance(
            target_to_obj, bounds=(0, TARGET_RADIUS), margin=jnp.linalg.norm(obj_init - target), sigmoid="long_tail"
        )
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            object_reach_radius=0.01,
            obj_radius=0.015,
            pad_success_thresh=0.05,
            xz_thresh=0.005,
            high_density=True,
        )
        reward = 2 * grasped
        reward = jnp.where((tcp_to_obj < 0.02) & (tcp_opened > 0), reward + 1.0 + reward + 5.0 * in_place, reward)
        reward = jnp.where(target_to_obj < TARGET_RADIUS, 10.0, reward)
        grasp_success = v.touching("objGeom") & (tcp_opened > 0) & (obj[2] - 0.02 > obj_init[2])
        return reward, dict(
            success=target_to_obj <= TARGET_RADIUS,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=grasp_success,
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, puck, goal = obs[:3], obs[4:7] + jnp.array([-0.005, 0, 0]), obs[-3:]
        xy_far = jnp.linalg.norm(hand[:2] - puck[:2]) > 0.02
        to = first(
            [xy_far, jnp.abs(hand[2] - puck[2]) > 0.04],
            [puck + jnp.array([0.0, 0.0, 0.2]), puck + jnp.array([0.0, 0.0, 0.03])],
            goal,
        )
        raw_puck = obs[4:7]
        grab = jnp.where(
            (jnp.linalg.norm(hand[:2] - raw_puck[:2]) > 0.02) | (jnp.abs(hand[2] - raw_puck[2]) > 0.10), 0.0, 0.6
        )
        return action(move(hand, to, p=10.0), grab)


@register
class PickPlace(_PuckTask):
    name = "pick-place-v3"
    xml = "sawyer_xyz/sawyer_pick_place_v3.xml"
    reset_low = (-0.1, 0.6, 0.02, -0.1, 0.8, 0.05)
    reset_high = (0.1, 0.7, 0.02, 0.1, 0.9, 0.3)
    goal_low = (-0.1, 0.8, 0.05)
    goal_high = (0.1, 0.9, 0.3)

    def reset(self, sim, rv):
        return place_puck(sim, self.hand_init_pos, rv)

    def _caging(self, v, c, act, obj):
        """SawyerPickPlaceEnvV3's own _gripper_caging_reward. Upstream's init_left_pad /
        init_right_pad are `get_body_com` results, i.e. live views of data.xpos, so they
        always equal the current pad positions; we keep that behaviour (parity)."""
        pad_margin, xz_margin_ok, obj_radius = 0.05, 0.005, 0.015
        tcp = v.tcp_center
        left, right = v.body_pos("leftpad"), v.body_pos("rightpad")
        right_margin = jnp.abs(jnp.abs(obj[1] - right[1]) - pad_margin)
        left_margin = jnp.abs(jnp.abs(obj[1] - left[1]) - pad_margin)
        right_caging = R.tolerance(
            obj[1] - right[1], bounds=(obj_radius, pad_margin), margin=right_margin, sigmoid="long_tail"
        )
        left_caging = R.tolerance(
            left[1] - obj[1], bounds=(obj_radius, pad_margin), margin=left_margin, sigmoid="long_tail"
        )
        y_caging = R.hamacher_product(left_caging, right_caging)
        xz = jnp.array([0, 2])
        tcp_obj_xz = jnp.linalg.norm(tcp[xz] - obj[xz])
        xz_margin = jnp.linalg.norm(c["obj_init_pos"][xz] - c["init_tcp"][xz]) - xz_margin_ok
        xz_caging = R.tolerance(tcp_obj_xz, bounds=(0, xz_margin_ok), margin=xz_margin, sigmoid="long_tail")
        closed = jnp.minimum(jnp.maximum(0, act[-1]), 1)
        caging = R.hamacher_product(y_caging, xz_caging)
        gripping = jnp.where(caging > 0.97, closed, 0.0)
        return (R.hamacher_product(caging, gripping) + caging) / 2

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        obj_to_target = jnp.linalg.norm(obj - target)
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        in_place = R.tolerance(
            obj_to_target, bounds=(0, TARGET_RADIUS), margin=jnp.linalg.norm(obj_init - target), sigmoid="long_tail"
        )
        grasped = self._caging(v, c, act, obj)
        reward = R.hamacher_product(grasped, in_place)
        lifted = (tcp_to_obj < 0.02) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
        reward = jnp.where(lifted, reward + 1.0 + 5.0 * in_place, reward)
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        grasp_success = v.touching("objGeom") & (tcp_opened > 0) & (obj[2] - 0.02 > obj_init[2])
        return reward, dict(
            success=obj_to_target <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=grasp_success,
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, gripper, goal = obs[:3], obs[3], obs[-3:]
        puck = obs[4:7] + jnp.array([-0.005, 0, 0])
        to = first(
            [
                jnp.linalg.norm(hand[:2] - puck[:2]) > 0.02,
                (jnp.abs(hand[2] - puck[2]) > 0.05) & (puck[-1] < 0.04),
                gripper > 0.73,
            ],
            [puck + jnp.array([0.0, 0.0, 0.1]), puck + jnp.array([0.0, 0.0, 0.03]), hand],
            goal,
        )
        grab = jnp.where(jnp.linalg.norm(hand - obs[4:7]) < 0.07, 1.0, 0.0)
        return action(move(hand, to, p=10.0), grab)
