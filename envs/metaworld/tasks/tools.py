"""hammer-v3, basketball-v3: a tool or ball carried to a fixed fixture (SawyerHammerEnvV3,
SawyerBasketballEnvV3 and their scripted policies).

Upstream's `reset()` runs `reset_model` twice (the second after mj_resetData), so the
call that counts starts its hand reset with the first call's model edits in place; the
basketball reset applies its hoop edit before the hand reset to match (no measurable
difference there; hammer's only edit is the XML's own box position).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, set_obj_xyz

HAMMER_HANDLE_LENGTH = 0.14


def _f32(*xs):
    """Upstream stores these starts as float32 arrays; MuJoCo reads them widened."""
    return tuple(float(x) for x in np.float32(xs))


@register
class Hammer(Task):
    name = "hammer-v3"
    xml = "sawyer_xyz/sawyer_hammer.xml"
    hand_init_pos = (0.0, 0.4, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.1, 0.4, 0.0)
    reset_high = (0.1, 0.5, 0.0)
    goal_low = (0.2399, 0.7399, 0.109)
    goal_high = (0.2401, 0.7401, 0.111)

    def reset(self, sim, rv):
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("box", np.array([0.24, 0.85, 0.0]))  # the XML's own position
        target = sim.view().site_pos("goal")  # read before any mj_forward (the box is static)
        sim = set_obj_xyz(sim, rv)  # the hammer's free joint (qpos 9:12)
        return sim, dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp)

    def objects(self, v):
        pos = jnp.concatenate([v.body_pos("hammer"), v.body_pos("nail_link")])
        quat = jnp.concatenate([v.body_quat("hammer"), v.body_quat("nail_link")])
        return pos, quat

    def evaluate(self, v, c, obs, act):
        hand, hammer = obs[:3], obs[4:7]
        head = hammer + jnp.array([0.16, 0.06, 0.0])
        # the caging reward treats the object as a sphere: snap x to the hand's anywhere
        # along the handle
        near = jnp.abs(hammer[0] - hand[0]) < HAMMER_HANDLE_LENGTH / 2.0
        threshed = hammer.at[0].set(jnp.where(near, hand[0], hammer[0]))
        quat = jnp.maximum(1.0 - jnp.linalg.norm(obs[7:11] - jnp.array([1.0, 0.0, 0.0, 0.0])) / 0.4, 0.0)
        grab = R.gripper_caging_reward(
            v,
            c,
            act,
            threshed,
            object_reach_radius=0.01,
            obj_radius=0.015,
            pad_success_thresh=0.02,
            xz_thresh=0.01,
            high_density=True,
        )
        in_place = 0.1 * (head[2] > 0.02) + 0.9 * R.tolerance(
            jnp.linalg.norm(c["target_pos"] - head), bounds=(0, 0.02), margin=0.2, sigmoid="long_tail"
        )
        reward = (2.0 * grab + 6.0 * in_place) * quat
        success = v.joint_qpos("NailSlideJoint") > 0.09
        # the 10 only with a decent shaped reward (the nail alone is easy to knock in)
        reward = jnp.where(success & (reward > 5.0), 10.0, reward)
        return reward, dict(
            success=success,
            near_object=quat,
            grasp_success=grab >= 0.5,
            grasp_reward=grab,
            in_place_reward=in_place,
            obj_to_target=0.0,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, puck = obs[:3], obs[4:7] + jnp.array([-0.04, 0.0, -0.01])
        goal = jnp.array([0.24, 0.71, 0.11]) + jnp.array([-0.19, 0.0, 0.05])
        xy_far = jnp.linalg.norm(hand[:2] - puck[:2]) > 0.04
        xz = jnp.array([0, 2])
        to = first(
            [
                xy_far,
                (jnp.abs(hand[2] - puck[2]) > 0.05) & (puck[-1] < 0.03),
                jnp.linalg.norm(hand[xz] - goal[xz]) > 0.02,
            ],
            [
                puck + jnp.array([0.0, 0.0, 0.1]),
                puck + jnp.array([0.0, 0.0, 0.03]),
                jnp.stack([goal[0], hand[1], goal[2]]),
            ],
            goal,
        )
        grab = jnp.where(xy_far | (jnp.abs(hand[2] - puck[2]) > 0.1), 0.0, 0.8)
        return action(move(hand, to, p=10.0), grab)


@register
class Basketball(Task):
    name = "basketball-v3"
    xml = "sawyer_xyz/sawyer_basketball.xml"
    hand_init_pos = _f32(0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.1, 0.6, 0.0299, -0.1, 0.85, 0.0)
    reset_high = (0.1, 0.7, 0.0301, 0.1, 0.9 + 1e-7, 0.0)
    goal_low = tuple(np.array([-0.1, 0.85, 0.0]) + np.array([0, -0.083, 0.2499]))
    goal_high = tuple(np.array([0.1, 0.9 + 1e-7, 0.0]) + np.array([0, -0.083, 0.2501]))
    TARGET_RADIUS = 0.08
    BALL_Z = float(np.float32(0.03))  # init_config's obj_init_pos (float32) keeps the ball's z

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the ball and the hoop are closer than 15 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.15

    def reset(self, sim, rv):
        xp = sim.xp
        basket = rv[3:]
        sim = sim.set_body_pos("basket_goal", basket)  # the first reset_model call's edit
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        obj = xp.concatenate([rv[:2], xp.asarray([self.BALL_Z])])
        sim = sim.set_body_pos("basket_goal", basket)
        sim = set_obj_xyz(sim, obj)
        # upstream keeps `data.site("goal").xpos`, a live view, read here after the forward
        # of _set_obj_xyz (the hoop is static, so it keeps this value). Upstream then writes
        # it back as the site's model pos (`model.site("goal").pos = ...`); we leave that out:
        # the site sits at its body's frame origin (site_sameframe), so MuJoCo C ignores its
        # site_pos, whereas MJX (which always adds site_pos) would move the site to twice the
        # hoop's position.
        target = sim.view().site_pos("goal")
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    def objects(self, v):
        return v.body_pos("bsktball"), v.body_quat("bsktball")

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened, obj_init = obs[4:7], obs[3], c["obj_init_pos"]
        target = c["target_pos"].at[2].set(0.3)  # just above the hoop
        scale = jnp.array([1.0, 1.0, 2.0])
        target_to_obj = jnp.linalg.norm((obj - target) * scale)
        in_place = R.tolerance(
            target_to_obj,
            bounds=(0, self.TARGET_RADIUS),
            margin=jnp.linalg.norm((obj_init - target) * scale),
            sigmoid="long_tail",
        )
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            object_reach_radius=0.01,
            obj_radius=0.025,
            pad_success_thresh=0.06,
            xz_thresh=0.005,
            high_density=True,
        )
        lifted = (tcp_to_obj < 0.035) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
        grasped = jnp.where(lifted, 1.0, grasped)
        reward = R.hamacher_product(grasped, in_place)
        reward = jnp.where(lifted, reward + 1.0 + 5.0 * in_place, reward)
        reward = jnp.where(target_to_obj < self.TARGET_RADIUS, 10.0, reward)
        return reward, dict(
            success=target_to_obj <= self.TARGET_RADIUS,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=(tcp_opened > 0) & (obj[2] - 0.03 > obj_init[2]),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, raw_ball = obs[:3], obs[4:7]
        ball = raw_ball + jnp.array([0.0, 0.0, 0.01])
        hoop = jnp.stack([obs[-3], jnp.float32(0.875), jnp.float32(0.35)])  # y: mid of its range
        xy_far = jnp.linalg.norm(hand[:2] - ball[:2]) > 0.04
        to = first(
            [xy_far, jnp.abs(hand[2] - ball[2]) > 0.025, jnp.abs(ball[2] - hoop[2]) > 0.025],
            [ball + jnp.array([0.0, 0.0, 0.3]), ball, jnp.stack([hand[0], hand[1], hoop[2]])],
            hoop,
        )
        grab = jnp.where(
            (jnp.linalg.norm(hand[:2] - raw_ball[:2]) > 0.04) | (jnp.abs(hand[2] - raw_ball[2]) > 0.15), -1.0, 0.6
        )
        return action(move(hand, to, p=25.0), grab)
