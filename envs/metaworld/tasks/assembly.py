"""assembly-v3, disassemble-v3: a round nut with a wrench handle and a peg
(SawyerNutAssemblyEnvV3, SawyerNutDisassembleEnvV3 and their scripted policies).

Both share sawyer_assembly_peg.xml: the nut is a free body (qpos 9:16); the observed
object is the handle site "RoundNut-8", the reward follows the nut's centre site "RoundNut".

Upstream's `reset()` runs `reset_model` twice (once itself, once inside gymnasium's reset
after mj_resetData), so the call that counts starts its hand reset with the first call's
model edits (the peg's position) already in place. For disassemble that matters: the nut
settles from the XML's spot onto the moved peg, so its pose after the hand reset (whose
orientation _set_obj_xyz keeps) differs. Both resets apply the edits before the hand reset
(for assembly it makes no measurable difference).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, set_obj_xyz

WRENCH_HANDLE_LENGTH = 0.02
IDEAL_NUT_QUAT = jnp.array([0.707, 0.0, 0.0, 0.707])  # the nut lying flat


def _f32(*xs):
    """Upstream stores these starts as float32 arrays; MuJoCo reads them widened."""
    return tuple(float(x) for x in np.float32(xs))


class _NutTask(Task):
    xml = "sawyer_xyz/sawyer_assembly_peg.xml"
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the nut and the peg are closer than 10 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[-3:-1]) >= 0.1

    def objects(self, v):
        return v.site_pos("RoundNut-8"), v.body_quat("RoundNut")

    @staticmethod
    def _wrench_threshed(obs):
        """The handle position with x snapped to the hand's while the hand is within half a
        handle length in x (so the sphere-shaped caging reward accepts a grip anywhere
        along the handle)."""
        hand, wrench = obs[:3], obs[4:7]
        near = jnp.abs(wrench[0] - hand[0]) < WRENCH_HANDLE_LENGTH / 2.0
        return wrench.at[0].set(jnp.where(near, hand[0], wrench[0]))

    @staticmethod
    def _reward_quat(obs):
        error = jnp.linalg.norm(obs[7:11] - IDEAL_NUT_QUAT)
        return jnp.maximum(1.0 - error / 0.4, 0.0)

    @staticmethod
    def _info(reward, grab, quat, in_place, success):
        return dict(
            success=success,
            near_object=quat,
            grasp_success=grab >= 0.5,
            grasp_reward=grab,
            in_place_reward=in_place,
            obj_to_target=0.0,
            unscaled_reward=reward,
        )


@register
class Assembly(_NutTask):
    name = "assembly-v3"
    hand_init_pos = _f32(0, 0.6, 0.2)
    reset_low = (0.0, 0.6, 0.02, -0.1, 0.75, 0.1)
    reset_high = (0.0, 0.6, 0.02, 0.1, 0.85, 0.1)
    goal_low = (-0.1, 0.75, 0.1)
    goal_high = (0.1, 0.85, 0.1)

    def _edits(self, sim, target):
        sim = sim.set_body_pos("peg", target - np.array([0.0, 0.0, 0.05]))
        return sim.set_site_pos("pegTop", target)

    def reset(self, sim, rv):
        obj, target = rv[:3], rv[-3:]
        sim = self._edits(sim, target)  # the first reset_model call's edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = set_obj_xyz(sim, obj)
        sim = self._edits(sim, target)  # (no mj_forward after: the data keeps the old peg)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    @staticmethod
    def _reward_pos(wrench_center, target):
        """A funnel around the peg: 0.9 for the nut's centre near a target height that
        rises (log) with the x-y distance from the peg, 0.1 for lifting."""
        pos_error = target - wrench_center
        radius = jnp.linalg.norm(pos_error[:2])
        success = (radius < 0.02) & (pos_error[2] > 0.0)
        threshold = jnp.where(success, 0.02, 0.01)
        above = radius > threshold
        target_height = jnp.where(above, 0.02 * jnp.log(jnp.where(above, radius - threshold, 1.0)) + 0.2, 0.0)
        pos_error = pos_error.at[2].set(target_height - wrench_center[2])
        scale = jnp.array([1.0, 1.0, 3.0])
        lifted = (wrench_center[2] > 0.02) | (radius < threshold)
        in_place = 0.1 * lifted + 0.9 * R.tolerance(
            jnp.linalg.norm(pos_error * scale), bounds=(0, 0.02), margin=0.4, sigmoid="long_tail"
        )
        return in_place, success

    def evaluate(self, v, c, obs, act):
        quat = self._reward_quat(obs)
        grab = R.gripper_caging_reward(
            v,
            c,
            act,
            self._wrench_threshed(obs),
            object_reach_radius=0.01,
            obj_radius=0.015,
            pad_success_thresh=0.02,
            xz_thresh=0.01,
            medium_density=True,
        )
        in_place, success = self._reward_pos(v.site_pos("RoundNut"), c["target_pos"])
        reward = jnp.where(success, 10.0, (2.0 * grab + 6.0 * in_place) * quat)
        return reward, self._info(reward, grab, quat, in_place, success)

    def expert(self, obs):
        hand, wrench, peg = obs[:3], obs[4:7] + jnp.array([-0.02, 0.0, 0.0]), obs[-3:] + jnp.array([0.12, 0.0, 0.14])
        xy_far = jnp.linalg.norm(hand[:2] - wrench[:2]) > 0.02
        to = first(
            [
                xy_far,
                jnp.linalg.norm(hand[:2] - peg[:2]) <= 0.02,  # over the peg: drop onto it
                jnp.abs(hand[2] - wrench[2]) > 0.05,
                jnp.abs(hand[2] - peg[2]) > 0.04,
            ],
            [
                wrench + jnp.array([0.0, 0.0, 0.1]),
                peg + jnp.array([0.0, 0.0, -0.2]),
                wrench + jnp.array([0.0, 0.0, 0.03]),
                jnp.stack([hand[0], hand[1], peg[2]]),
            ],
            peg,
        )
        grab = jnp.where(xy_far | (jnp.abs(hand[2] - wrench[2]) > 0.12), 0.0, 0.6)
        return action(move(hand, to, p=10.0), grab)


@register
class Disassemble(_NutTask):
    name = "disassemble-v3"
    hand_init_pos = _f32(0, 0.4, 0.2)
    reset_low = (0.0, 0.6, 0.025, -0.1, 0.6, 0.1699)
    reset_high = (0.1, 0.75, 0.02501, 0.1, 0.75, 0.1701)
    goal_low = tuple(np.array([-0.1, 0.6, 0.1699]) + np.array([0.0, 0.0, 0.005]))
    goal_high = tuple(np.array([0.1, 0.75, 0.1701]) + np.array([0.0, 0.0, 0.005]))

    def _edits(self, sim, obj):
        sim = sim.set_body_pos("peg", obj + np.array([0.0, 0.0, 0.03]))
        return sim.set_site_pos("pegTop", obj + np.array([0.0, 0.0, 0.08]))

    def reset(self, sim, rv):
        obj = rv[:3]
        target = obj + np.array([0.0, 0.0, 0.15])  # the goal half of rv is unused
        sim = self._edits(sim, obj)  # the first reset_model call's edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = self._edits(sim, obj).forward()
        sim = set_obj_xyz(sim, obj)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        target = c["target_pos"]
        quat = self._reward_quat(obs)
        grab = R.gripper_caging_reward(
            v,
            c,
            act,
            self._wrench_threshed(obs),
            object_reach_radius=0.01,
            obj_radius=0.015,
            pad_success_thresh=0.02,
            xz_thresh=0.01,
            high_density=True,
        )
        wrench_center = v.site_pos("RoundNut")
        pos_error = target + jnp.array([0.0, 0.0, 0.1]) - wrench_center
        in_place = 0.1 * (wrench_center[2] > 0.02) + 0.9 * R.tolerance(
            jnp.linalg.norm(pos_error), bounds=(0, 0.02), margin=0.2, sigmoid="long_tail"
        )
        success = obs[6] > target[2]
        reward = jnp.where(success, 10.0, (2.0 * grab + 6.0 * in_place) * quat)
        return reward, self._info(reward, grab, quat, in_place, success)

    def expert(self, obs):
        hand, wrench = obs[:3], obs[4:7] + jnp.array([-0.02, 0.0, 0.01])
        xy_far = jnp.linalg.norm(hand[:2] - wrench[:2]) > 0.02
        to = first(
            [xy_far, jnp.abs(hand[2] - wrench[2]) > 0.03],
            [wrench + jnp.array([0.0, 0.0, 0.1]), wrench],
            hand + jnp.array([0.0, 0.0, 0.1]),
        )
        grab = jnp.where(xy_far | (jnp.abs(hand[2] - wrench[2]) > 0.07), 0.0, 0.8)
        return action(move(hand, to, p=10.0), grab)
