"""peg-insert-side-v3, peg-unplug-side-v3: a peg and a box with a side hole
(SawyerPegInsertionSideEnvV3, SawyerPegUnplugSideEnvV3 and their scripted policies).

Upstream's `reset()` runs `reset_model` twice (the second after mj_resetData), so the
call that counts starts its hand reset with the first call's model edits (the box moved)
already in place. For peg-unplug this matters: the plug starts at the XML's spot while it
settles, inside or against the moved box, and its angular velocity survives the task's
own _set_obj_xyz. Both resets apply the edits before the hand reset for that reason.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, put, set_obj_xyz


def rect_prism_tolerance(curr, zero, one):
    """reward_utils.rect_prism_tolerance: inside the box spanned by the corners `zero` and
    `one`, the product of curr's per-axis fractions from zero towards one; 1 outside."""
    lo, hi = jnp.minimum(zero, one), jnp.maximum(zero, one)
    inside = jnp.all((lo <= curr) & (curr <= hi))
    return jnp.where(inside, jnp.prod((curr - zero) / (one - zero)), 1.0)


class _SideTask(Task):
    hand_init_pos = (0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)


@register
class PegInsertSide(_SideTask):
    name = "peg-insert-side-v3"
    xml = "sawyer_xyz/sawyer_peg_insertion_side.xml"
    reset_low = (0.0, 0.5, 0.02, -0.35, 0.4, -0.001)
    reset_high = (0.2, 0.7, 0.02, -0.25, 0.7, 0.001)
    goal_low = tuple(np.array([-0.35, 0.4, -0.001]) + np.array([0.03, 0.0, 0.13]))
    goal_high = tuple(np.array([-0.25, 0.7, 0.001]) + np.array([0.03, 0.0, 0.13]))
    TARGET_RADIUS = 0.07

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the peg and the box are closer than 10 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.1

    def _edits(self, sim, box, target):
        return sim.set_body_pos("box", box).set_site_pos("goal", target)

    def reset(self, sim, rv):
        peg, box = rv[:3], rv[3:]
        target = box + np.array([0.03, 0.0, 0.13])
        sim = self._edits(sim, box, target)  # the first reset_model call's edits
        sim = sim.reset_hand(self.hand_init_pos)
        v = sim.view()
        # the peg head where the settled peg left it, before the peg is moved (a copy)
        consts = dict(init_tcp=v.tcp_center, peg_head_init=v.site_pos("pegHead"))
        sim = set_obj_xyz(sim, peg)
        sim = self._edits(sim, box, target)
        return sim, dict(consts, target_pos=target, obj_init_pos=peg)

    def objects(self, v):
        return v.site_pos("pegGrasp"), R.quat_from_xmat(v.site_xmat("pegGrasp"))

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened, target, obj_init = obs[4:7], obs[3], c["target_pos"], c["obj_init_pos"]
        head = v.site_pos("pegHead")
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        scale = jnp.array([1.0, 2.0, 2.0])  # force a pick-up before the insertion
        obj_to_target = jnp.linalg.norm((head - target) * scale)
        in_place = R.tolerance(
            obj_to_target,
            bounds=(0, self.TARGET_RADIUS),
            margin=jnp.linalg.norm((c["peg_head_init"] - target) * scale),
            sigmoid="long_tail",
        )
        # two boxes in front of the hole (below and above it) that scale the in-place reward
        # down towards their near corner, so that the head comes in level with the hole
        box1 = rect_prism_tolerance(
            head,
            zero=v.site_pos("bottom_right_corner_collision_box_1"),
            one=v.site_pos("top_left_corner_collision_box_1"),
        )
        box2 = rect_prism_tolerance(
            head,
            zero=v.site_pos("bottom_right_corner_collision_box_2"),
            one=v.site_pos("top_left_corner_collision_box_2"),
        )
        in_place = R.hamacher_product(in_place, R.hamacher_product(box2, box1))
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            object_reach_radius=0.01,
            obj_radius=0.0075,
            pad_success_thresh=0.03,
            xz_thresh=0.005,
            high_density=True,
        )
        lifted = (tcp_to_obj < 0.08) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
        grasped = jnp.where(lifted, 1.0, grasped)
        reward = R.hamacher_product(grasped, in_place)
        reward = jnp.where(lifted, reward + 1.0 + 5 * in_place, reward)
        reward = jnp.where(obj_to_target <= 0.07, 10.0, reward)
        grasp_success = (tcp_to_obj < 0.02) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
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
        hand, peg = obs[:3], obs[4:7]
        hole = jnp.stack([jnp.float32(-0.35), obs[-2], jnp.float32(0.16)])  # x: overshoot is harmless
        xy_far = jnp.linalg.norm(hand[:2] - peg[:2]) > 0.04
        to = first(
            [xy_far, jnp.abs(hand[2] - peg[2]) > 0.025, jnp.linalg.norm(peg[1:] - hole[1:]) > 0.03],
            [peg + jnp.array([0.0, 0.0, 0.3]), peg, hole + jnp.array([0.4, 0.0, 0.0])],
            hole,
        )
        grab = jnp.where(xy_far | (jnp.abs(hand[2] - peg[2]) > 0.15), -1.0, 0.6)
        return action(move(hand, to, p=25.0), grab)


@register
class PegUnplugSide(_SideTask):
    name = "peg-unplug-side-v3"
    xml = "sawyer_xyz/sawyer_peg_unplug_side.xml"
    reset_low = (-0.25, 0.6, -0.001)
    reset_high = (-0.15, 0.8, 0.001)
    goal_low = tuple(np.array([-0.25, 0.6, -0.001]) + np.array([0.194, 0.0, 0.131]))
    goal_high = tuple(np.array([-0.15, 0.8, 0.001]) + np.array([0.194, 0.0, 0.131]))

    def reset(self, sim, rv):
        xp = sim.xp
        plug = rv + np.array([0.044, 0.0, 0.131])
        target = plug + np.array([0.15, 0.0, 0.0])
        sim = sim.set_body_pos("box", rv).set_site_pos("goal", target)  # the first call's edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("box", rv)
        # the task's own _set_obj_xyz: the plug upright at plug, only its linear velocity zeroed
        qpos = put(xp, sim.qpos, slice(9, 16), xp.concatenate([plug, xp.asarray([1.0, 0.0, 0.0, 0.0])]))
        sim = sim.set_state(qpos, put(xp, sim.qvel, slice(9, 12), 0.0))
        obj_init = sim.view().site_pos("pegEnd")
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj_init, init_tcp=init_tcp)

    def objects(self, v):
        return v.site_pos("pegEnd"), v.body_quat("plug1")

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened, target, obj_init = obs[4:7], obs[3], c["target_pos"], c["obj_init_pos"]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        obj_to_target = jnp.linalg.norm(obj - target)
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            object_reach_radius=0.01,
            obj_radius=0.025,
            pad_success_thresh=0.05,
            xz_thresh=0.005,
            desired_gripper_effort=0.8,
            high_density=True,
        )
        in_place = R.tolerance(
            obj_to_target, bounds=(0, 0.05), margin=jnp.linalg.norm(obj_init - target), sigmoid="long_tail"
        )
        grasp_success = (tcp_opened > 0.5) & (obj[0] - obj_init[0] > 0.015)
        reward = 2 * grasped
        reward = jnp.where(grasp_success & (tcp_to_obj < 0.035), 1 + 2 * grasped + 5 * in_place, reward)
        reward = jnp.where(obj_to_target <= 0.05, 10.0, reward)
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
        hand, peg = obs[:3], obs[4:7] + jnp.array([-0.02, 0.0, 0.035])
        xy_far = jnp.linalg.norm(hand[:2] - peg[:2]) > 0.04
        to = first(
            [xy_far, jnp.abs(hand[2] - 0.15) > 0.02],
            [peg + jnp.array([0.0, 0.0, 0.2]), jnp.stack([peg[0], peg[1], jnp.float32(0.15)])],
            hand + jnp.array([0.01, 0.0, 0.0]),
        )
        grab = jnp.where(xy_far | (jnp.abs(hand[2] - peg[2]) > 0.15), -1.0, 0.1)
        return action(move(hand, to, p=25.0), grab)
