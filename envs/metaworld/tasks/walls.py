"""reach-wall-v3, push-wall-v3, pick-place-wall-v3: the puck tasks with a wall between the
puck and the goal (SawyerReachWallEnvV3, SawyerPushWallEnvV3, SawyerPickPlaceWallEnvV3 and
their scripted policies)."""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, place_puck, set_obj_xyz
from .reach_push_pick import reach_reward

TARGET_RADIUS = 0.05


def _inside(x, lo, hi):
    return (lo <= x) & (x <= hi)


class _WallTask(Task):
    hand_init_pos = (0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.05, 0.6, 0.015, -0.05, 0.85, 0.05)
    reset_high = (0.05, 0.65, 0.015, 0.05, 0.9, 0.3)
    goal_low = (-0.05, 0.85, 0.05)
    goal_high = (0.05, 0.9, 0.3)
    touch_geoms = ("objGeom",)

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the puck and the goal are closer than 15 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.15

    def objects(self, v):
        return v.geom_pos("objGeom"), self.geom_quat(v, "objGeom")

    def _info(self, v, c, obs, reward, tcp_to_obj, obj_to_target, grasped, in_place):
        obj, tcp_opened = obs[4:7], obs[3]
        grasp_success = v.touching("objGeom") & (tcp_opened > 0) & (obj[2] - 0.02 > c["obj_init_pos"][2])
        return dict(
            success=obj_to_target <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=grasp_success,
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )


@register
class ReachWall(_WallTask):
    name = "reach-wall-v3"
    xml = "sawyer_xyz/sawyer_reach_wall_v3.xml"

    def objects(self, v):
        return v.body_pos("obj"), self.geom_quat(v, "objGeom")

    def reset(self, sim, rv):
        return place_puck(sim, self.hand_init_pos, rv)

    def evaluate(self, v, c, obs, act):
        reward, tcp_to_target, in_place = reach_reward(v, c, self.hand_init_pos)
        return reward, dict(
            success=tcp_to_target <= 0.05,
            near_object=0.0,
            grasp_success=0.0,
            grasp_reward=0.0,
            in_place_reward=in_place,
            obj_to_target=tcp_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, goal = obs[:3], obs[-3:]
        # about to hit the wall: climb while still heading for the goal
        wall = _inside(hand[0], -0.1, 0.3) & _inside(hand[1], 0.60, 0.80) & (hand[2] < 0.25)
        to = jnp.where(wall, goal + jnp.array([0.0, 0.0, 1.0]), goal)
        return action(move(hand, to, p=5.0), 0.0)


@register
class PushWall(_WallTask):
    name = "push-wall-v3"
    xml = "sawyer_xyz/sawyer_push_wall_v3.xml"
    reset_low = (-0.05, 0.6, 0.015, -0.05, 0.85, 0.01)
    reset_high = (0.05, 0.65, 0.015, 0.05, 0.9, 0.02)
    goal_low = (-0.05, 0.85, 0.01)
    goal_high = (0.05, 0.9, 0.02)

    def reset(self, sim, rv):
        xp = sim.xp
        sim = sim.reset_hand(self.hand_init_pos)
        v = sim.view()
        init_tcp = v.tcp_center
        obj_z = v.geom_pos("objGeom")[2]  # adjust_initObjPos keeps the geom's resting height
        target = xp.concatenate([rv[3:5], obj_z[None]])
        obj = xp.concatenate([rv[:2], obj_z[None]])
        sim = sim.set_site_pos("goal", target)
        sim = set_obj_xyz(sim, obj)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        midpoint = jnp.stack([-0.05, 0.77, obj[2]])
        scale = jnp.array([3.0, 1.0, 1.0])
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        obj_to_mid = jnp.linalg.norm((obj - midpoint) * scale)
        obj_to_mid_init = jnp.linalg.norm((obj_init - midpoint) * scale)
        obj_to_target = jnp.linalg.norm(obj - target)
        obj_to_target_init = jnp.linalg.norm(obj_init - target)
        in_place1 = R.tolerance(obj_to_mid, bounds=(0, TARGET_RADIUS), margin=obj_to_mid_init, sigmoid="long_tail")
        in_place2 = R.tolerance(
            obj_to_target, bounds=(0, TARGET_RADIUS), margin=obj_to_target_init, sigmoid="long_tail"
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
        near = (tcp_to_obj < 0.02) & (tcp_opened > 0)
        reward = first(
            [near & (obj[1] > 0.75), near],
            [2 * grasped + 1.0 + 4.0 + 3.0 * in_place2, 2.0 * grasped + 1.0 + 4.0 * in_place1],
            2 * grasped,
        )
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        return reward, self._info(v, c, obs, reward, tcp_to_obj, obj_to_target, grasped, in_place2)

    def expert(self, obs):
        hand, goal = obs[:3], obs[-3:]
        obj = obs[4:7] + jnp.array([-0.005, 0, 0])
        # the wall between puck and goal: go round it (left, then forward)
        wall_ahead = _inside(obj[0], -0.1, 0.3) & _inside(obj[1], 0.65, 0.75)
        beside_wall = ((-0.15 < obj[0]) & (obj[0] < 0.05) | (0.15 < obj[0]) & (obj[0] < 0.35)) & _inside(
            obj[1], 0.695, 0.755
        )
        to = first(
            [jnp.linalg.norm(hand[:2] - obj[:2]) > 0.02, jnp.abs(hand[2] - obj[2]) > 0.04, wall_ahead, beside_wall],
            [
                obj + jnp.array([0.0, 0.0, 0.2]),
                obj + jnp.array([0.0, 0.0, 0.03]),
                hand + jnp.array([-1.0, 0, 0]),
                hand + jnp.array([0, 1.0, 0]),
            ],
            goal,
        )
        raw = obs[4:7]
        grab = jnp.where((jnp.linalg.norm(hand[:2] - raw[:2]) > 0.02) | (jnp.abs(hand[2] - raw[2]) > 0.1), 0.0, 0.6)
        return action(move(hand, to, p=10.0), grab)


@register
class PickPlaceWall(_WallTask):
    name = "pick-place-wall-v3"
    xml = "sawyer_xyz/sawyer_pick_place_wall_v3.xml"

    def reset(self, sim, rv):
        # (upstream's adjust_initObjPos result is overwritten by the variation right away)
        return place_puck(sim, self.hand_init_pos, rv)

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        midpoint = jnp.stack([target[0], 0.77, 0.25])
        scale = jnp.array([1.0, 1.0, 3.0])
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        obj_to_mid = jnp.linalg.norm((obj - midpoint) * scale)
        obj_to_mid_init = jnp.linalg.norm((obj_init - midpoint) * scale)
        obj_to_target = jnp.linalg.norm(obj - target)
        obj_to_target_init = jnp.linalg.norm(obj_init - target)
        in_place1 = R.tolerance(obj_to_mid, bounds=(0, TARGET_RADIUS), margin=obj_to_mid_init, sigmoid="long_tail")
        in_place2 = R.tolerance(
            obj_to_target, bounds=(0, TARGET_RADIUS), margin=obj_to_target_init, sigmoid="long_tail"
        )
        grasped = R.gripper_caging_reward(
            v, c, act, obj, obj_radius=0.015, pad_success_thresh=0.05, object_reach_radius=0.01, xz_thresh=0.005
        )
        both = R.hamacher_product(grasped, in_place1)
        lifted = (tcp_to_obj < 0.02) & (tcp_opened > 0) & (obj[2] - 0.015 > obj_init[2])
        reward = first(
            [lifted & (obj[1] > 0.75), lifted], [both + 1.0 + 4.0 + 3.0 * in_place2, both + 1.0 + 4.0 * in_place1], both
        )
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        return reward, self._info(v, c, obs, reward, tcp_to_obj, obj_to_target, grasped, in_place2)

    def expert(self, obs):
        hand, goal = obs[:3], obs[-3:]
        puck = obs[4:7] + jnp.array([-0.005, 0, 0])
        over_wall = _inside(hand[0], -0.15, 0.35) & _inside(hand[1], 0.60, 0.80)
        to = first(
            [
                jnp.linalg.norm(hand[:2] - puck[:2]) > 0.015,
                (jnp.abs(hand[2] - puck[2]) > 0.04) & (puck[-1] < 0.03),
                over_wall & (hand[2] < 0.25),  # straight up, clear of the wall
                over_wall & (hand[2] < 0.35),  # to the goal, staying above the wall
                jnp.abs(hand[2] - goal[2]) > 0.01,
            ],
            [
                puck + jnp.array([0.0, 0.0, 0.1]),
                puck + jnp.array([0.0, 0.0, 0.03]),
                hand + jnp.array([0.0, 0.0, 1.0]),
                jnp.stack([goal[0], goal[1], hand[2]]),
                jnp.stack([hand[0], hand[1], goal[2]]),
            ],
            goal,
        )
        raw = obs[4:7]
        grab = jnp.where((jnp.linalg.norm(hand[:2] - raw[:2]) > 0.015) | (jnp.abs(hand[2] - raw[2]) > 0.1), 0.0, 0.9)
        return action(move(hand, to, p=10.0), grab)
