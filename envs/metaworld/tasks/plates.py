"""plate-slide-v3, plate-slide-side-v3, plate-slide-back-v3, plate-slide-back-side-v3: slide
a puck on two slide joints into (or out of) a goal box (SawyerPlateSlide*EnvV3 and their
scripted policies)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, put

TARGET_RADIUS = 0.05
HAND_INIT_F32 = tuple(float(x) for x in np.float32([0.0, 0.6, 0.2]))  # upstream's float32 array


def set_puck_xy(sim, xy):
    """The plate envs' _set_obj_xyz: the two slide joints qpos[9:11] only; the velocities
    are kept as they are (not zeroed), then mj_forward."""
    return sim.set_state(put(sim.xp, sim.qpos, slice(9, 11), xy), sim.qvel)


class _Plate(Task):
    hand_init_pos = HAND_INIT_F32
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    PUCK_QPOS = (0.0, 0.0)

    def objects(self, v):
        return v.geom_pos("puck"), self.geom_quat(v, "puck")

    def _box_pos(self, rv):
        return None

    def reset(self, sim, rv):
        xp = sim.xp
        box = self._box_pos(rv)
        if box is not None:  # a model edit in place from the first reset_model call
            sim = sim.set_body_pos("puck_goal", box)
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        obj, target = rv[:3], rv[3:]
        if box is not None:
            sim = sim.set_body_pos("puck_goal", box)
        # (side/back write data.body("puck_goal").xpos: gone at the next mj_forward)
        sim = set_puck_xy(sim, xp.asarray(self.PUCK_QPOS))
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    def _terms(self, v, c, obs, shrink):
        """in_place and object_grasped; side/back variants subtract the radius from the margins."""
        obj, target = obs[4:7], c["target_pos"]
        tcp = v.tcp_center
        obj_to_target = jnp.linalg.norm(obj - target)
        in_place = R.tolerance(
            obj_to_target,
            bounds=(0, TARGET_RADIUS),
            margin=jnp.linalg.norm(c["obj_init_pos"] - target) - shrink,
            sigmoid="long_tail",
        )
        tcp_to_obj = jnp.linalg.norm(tcp - obj)
        grasped = R.tolerance(
            tcp_to_obj,
            bounds=(0, TARGET_RADIUS),
            margin=jnp.linalg.norm(c["init_tcp"] - c["obj_init_pos"]) - shrink,
            sigmoid="long_tail",
        )
        return tcp, obj_to_target, tcp_to_obj, in_place, grasped

    def _info(self, reward, obj_to_target, tcp_to_obj, grasped, in_place):
        return dict(
            success=obj_to_target <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=0.0,
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def evaluate(self, v, c, obs, act):
        # side, back and back-side: a pushing bonus once the tool is low beside the puck
        tcp, obj_to_target, tcp_to_obj, in_place, grasped = self._terms(v, c, obs, TARGET_RADIUS)
        reward = jnp.where((tcp[2] <= 0.03) & (tcp_to_obj < 0.07), 2.0 + 7.0 * in_place, 1.5 * grasped)
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        return reward, self._info(reward, obj_to_target, tcp_to_obj, grasped, in_place)


@register
class PlateSlide(_Plate):
    name = "plate-slide-v3"
    xml = "sawyer_xyz/sawyer_plate_slide.xml"
    reset_low = (0.0, 0.6, 0.0, -0.1, 0.85, 0.0)
    reset_high = (0.0, 0.6, 0.0, 0.1, 0.9, 0.0)
    goal_low = (-0.1, 0.85, 0.0)
    goal_high = (0.1, 0.9, 0.0)

    def _box_pos(self, rv):
        return rv[3:]

    def evaluate(self, v, c, obs, act):
        _, obj_to_target, tcp_to_obj, in_place, grasped = self._terms(v, c, obs, 0.0)
        reward = 8 * R.hamacher_product(grasped, in_place)
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        return reward, self._info(reward, obj_to_target, tcp_to_obj, grasped, in_place)

    def expert(self, obs):
        hand, shelf_x = obs[:3], obs[-3]
        puck = obs[4:7] + jnp.array([0.0, -0.055, 0.03])
        aligned = jnp.linalg.norm(hand[:2] - puck[:2]) <= 0.03
        to = first(
            [~aligned, jnp.abs(hand[2] - puck[2]) > 0.04],
            [puck + jnp.array([0.0, 0.0, 0.1]), puck],
            jnp.stack([shelf_x, 0.9, puck[2]]),
        )
        return action(move(hand, to, p=10.0), -1.0)


@register
class PlateSlideSide(_Plate):
    name = "plate-slide-side-v3"
    xml = "sawyer_xyz/sawyer_plate_slide_sideway.xml"
    reset_low = (0.0, 0.6, 0.0, -0.3, 0.54, 0.0)
    reset_high = (0.0, 0.6, 0.0, -0.25, 0.66, 0.0)
    goal_low = (-0.3, 0.54, 0.0)
    goal_high = (-0.25, 0.66, 0.0)

    def expert(self, obs):
        hand = obs[:3]
        puck = obs[4:7] + jnp.array([0.07, 0.0, -0.005])
        to = first(
            [jnp.linalg.norm(hand[:2] - puck[:2]) > 0.04, jnp.abs(hand[2] - puck[2]) > 0.04, hand[0] > -0.2],
            [puck + jnp.array([0.0, 0.0, 0.1]), puck, jnp.stack([hand[0] - 0.1, 0.6, hand[2]])],
            puck + jnp.array([-0.1, 0.0, 0.0]),
        )
        return action(move(hand, to, p=25.0), 1.0)


@register
class PlateSlideBack(_Plate):
    name = "plate-slide-back-v3"
    xml = "sawyer_xyz/sawyer_plate_slide.xml"
    reset_low = (0.0, 0.85, 0.0, -0.1, 0.6, 0.015)
    reset_high = (0.0, 0.85, 0.0, 0.1, 0.6, 0.015)
    goal_low = (-0.1, 0.6, 0.015)
    goal_high = (0.1, 0.6, 0.015)
    PUCK_QPOS = (0.0, 0.15)

    def expert(self, obs):
        hand = obs[:3]
        puck = obs[4:7] + jnp.array([0.0, -0.065, 0.025])
        to = first(
            [
                jnp.linalg.norm(hand[:2] - puck[:2]) > 0.01,
                jnp.abs(hand[2] - puck[2]) > 0.04,
                hand[1] > 0.7,
                hand[1] > 0.6,
            ],
            [
                puck + jnp.array([0.0, 0.0, 0.1]),
                puck,
                hand + jnp.array([0.0, -0.1, 0.0]),
                jnp.stack([0.15, 0.55, hand[2]]),
            ],
            jnp.stack([hand[0] - 0.1, 0.55, hand[2]]),
        )
        return action(move(hand, to, p=10.0), -1.0)


@register
class PlateSlideBackSide(_Plate):
    name = "plate-slide-back-side-v3"
    xml = "sawyer_xyz/sawyer_plate_slide_sideway.xml"
    reset_low = (-0.25, 0.6, 0.0, -0.05, 0.6, 0.015)
    reset_high = (-0.25, 0.6, 0.0, 0.15, 0.6, 0.015)
    goal_low = (-0.05, 0.6, 0.015)
    goal_high = (0.15, 0.6, 0.015)
    PUCK_QPOS = (-0.15, 0.0)

    def _box_pos(self, rv):
        return rv[:3]  # upstream puts the goal box at the puck's start, not at the goal

    def expert(self, obs):
        hand = obs[:3]
        puck = obs[4:7] + jnp.array([0.023, 0.0, 0.025])
        to = first(
            [jnp.linalg.norm(hand[:2] - puck[:2]) > 0.01, jnp.abs(hand[2] - puck[2]) > 0.04],
            [puck + jnp.array([0.0, 0.0, 0.07]), puck],
            jnp.stack([hand[0] + 0.1, 0.6, hand[2]]),
        )
        return action(move(hand, to, p=10.0), 1.0)
