"""stick-push-v3, stick-pull-v3: a stick used as a tool to move a thermos-like container on
two slide joints (SawyerStickPushEnvV3, SawyerStickPullEnvV3 and their scripted policies).

Both use sawyer_stick_obj.xml: the stick is a free body (qpos 9:16, qvel 9:15) and the
container slides in x and y (qpos 16:18, qvel 15:17). Upstream's `_set_obj_xyz` of these
tasks writes the container's qpos 16:18 but zeroes qvel 16:18, which (nv is 17) is only
the y slide's velocity, not the x slide's; we keep those indices (the container is at rest
after the hand reset anyway).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, set_obj_xyz

STICK_Z = 0.02  # init_config's stick_init_pos z (the stick's starting height)


class _StickTask(Task):
    xml = "sawyer_xyz/sawyer_stick_obj.xml"
    hand_init_pos = (0.0, 0.6, 0.2)
    hand_high = (0.5, 1.0, 0.5)
    touch_geoms = ("objGeom",)  # the stick
    container_qpos = (0.0, 0.0)  # obj_init_qpos: the container's slide positions

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the stick and the goal are closer than 10 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[-3:-1]) >= 0.1

    def _place(self, sim, stick):
        """_set_stick_xyz then _set_obj_xyz; returns the sim and the container's position."""
        sim = set_obj_xyz(sim, stick)
        sim = set_obj_xyz(sim, np.asarray(self.container_qpos), slice(16, 18), slice(16, 18))
        return sim, sim.view().body_pos("object")

    def objects(self, v):
        stick_quat = R.quat_from_xmat(v.body_xmat("stick"))
        return (jnp.concatenate([v.body_pos("stick"), self._container(v)]), jnp.concatenate([stick_quat, jnp.zeros(4)]))


@register
class StickPush(_StickTask):
    name = "stick-push-v3"
    hand_low = (-0.5, 0.40, 0.05)
    reset_low = (-0.08, 0.58, 0.000, 0.399, 0.55, 0.1319)
    reset_high = (-0.03, 0.62, 0.001, 0.401, 0.6, 0.1321)
    goal_low = (0.399, 0.55, 0.1319)
    goal_high = (0.401, 0.6, 0.1321)
    TARGET_RADIUS = 0.12

    @staticmethod
    def _container(v):
        return v.site_pos("insertion") + jnp.array([0.0, 0.09, 0.0])

    def reset(self, sim, rv):
        xp = sim.xp
        sim = sim.reset_hand(self.hand_init_pos)
        v = sim.view()
        init_tcp = v.tcp_center
        stick = xp.concatenate([rv[:2], xp.asarray([STICK_Z])])
        # the goal's height is the container's insertion site after the hand reset
        target = xp.concatenate([rv[-3:-1], v.site_pos("insertion")[-1:]])
        sim, obj_init = self._place(sim, stick)
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj_init, stick_init_pos=stick, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        tr, target, stick_init = self.TARGET_RADIUS, c["target_pos"], c["stick_init_pos"]
        stick, container, tcp_opened = obs[4:7] + jnp.array([0.015, 0.0, 0.0]), obs[11:14], obs[3]
        tcp_to_stick = jnp.linalg.norm(stick - v.tcp_center)
        stick_in_place = R.tolerance(
            jnp.linalg.norm(stick - target),
            bounds=(0, tr),
            margin=jnp.linalg.norm(stick_init - target) - tr,
            sigmoid="long_tail",
        )
        container_to_target = jnp.linalg.norm(container - target)
        container_in_place = R.tolerance(
            container_to_target,
            bounds=(0, tr),
            margin=jnp.linalg.norm(c["obj_init_pos"] - target) - tr,
            sigmoid="long_tail",
        )
        # the task's own caging reward: the base one about the stick's start, not the container's
        grasped = R.gripper_caging_reward(
            v,
            dict(c, obj_init_pos=stick_init),
            act,
            stick,
            obj_radius=0.04,
            pad_success_thresh=0.05,
            object_reach_radius=0.01,
            xz_thresh=0.01,
            high_density=True,
        )
        lifted = (tcp_to_stick < 0.02) & (tcp_opened > 0) & (stick[2] - 0.01 > stick_init[2])
        grasped = jnp.where(lifted, 1.0, grasped)
        reward = first(
            [lifted & (container_to_target <= tr), lifted],
            [10.0, 2.0 + 5.0 * stick_in_place + 3.0 * container_in_place],
            grasped,
        )
        grasp_success = v.touching("objGeom") & (tcp_opened > 0) & (obs[6] - 0.01 > stick_init[2])
        success = jnp.linalg.norm(container - target) <= 0.12
        return reward, dict(
            success=grasp_success & success,
            near_object=tcp_to_stick <= 0.03,
            grasp_success=grasp_success,
            grasp_reward=grasped,
            in_place_reward=stick_in_place,
            obj_to_target=container_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, stick, thermos = obs[:3], obs[4:7] + jnp.array([0.015, 0.0, 0.03]), obs[11:14]
        goal = obs[-3:] + jnp.array([0.0, 0.0, 0.132])
        to = first(
            [
                jnp.abs(stick[0] - thermos[0]) <= 0.04,  # stick at the container: push it
                jnp.linalg.norm(hand[:2] - stick[:2]) > 0.02,
                jnp.abs(hand[2] - stick[2]) > 0.02,
                jnp.abs(stick[1] - thermos[1]) > 0.02,
                jnp.abs(stick[2] - thermos[2]) > 0.02,
            ],
            [
                goal,
                stick + jnp.array([0.0, 0.0, 0.1]),
                stick,
                jnp.stack([stick[0], thermos[1], stick[2]]),
                jnp.stack([stick[0], thermos[1], thermos[2]]),
            ],
            thermos,
        )
        grab = jnp.where(
            (jnp.linalg.norm(hand[:2] - stick[:2]) > 0.02) | (jnp.abs(hand[2] - stick[2]) > 0.1), -1.0, 0.7
        )
        return action(move(hand, to, p=10.0), grab)


@register
class StickPull(_StickTask):
    name = "stick-pull-v3"
    hand_low = (-0.5, 0.35, 0.05)
    reset_low = (-0.1, 0.55, 0.000, 0.35, 0.45, 0.0199)
    reset_high = (0.0, 0.65, 0.001, 0.45, 0.55, 0.0201)
    goal_low = (0.35, 0.45, 0.0199)
    goal_high = (0.45, 0.55, 0.0201)
    container_qpos = (0.0, 0.09)
    TARGET_RADIUS = 0.05

    @staticmethod
    def _container(v):
        return v.site_pos("insertion")

    def reset(self, sim, rv):
        xp = sim.xp
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        stick = xp.concatenate([rv[:2], xp.asarray([STICK_Z])])
        target = xp.concatenate([rv[-3:-1], xp.asarray([STICK_Z])])
        sim, obj_init = self._place(sim, stick)
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj_init, stick_init_pos=stick, init_tcp=init_tcp)

    @staticmethod
    def _inserted(handle, end_of_stick):
        return (
            (end_of_stick[0] >= handle[0])
            & (jnp.abs(end_of_stick[1] - handle[1]) <= 0.040)
            & (jnp.abs(end_of_stick[2] - handle[2]) <= 0.060)
        )

    def evaluate(self, v, c, obs, act):
        tr, target, stick_init, obj_init = self.TARGET_RADIUS, c["target_pos"], c["stick_init_pos"], c["obj_init_pos"]
        stick, handle, tcp_opened = obs[4:7], obs[11:14], obs[3]
        end_of_stick = v.site_pos("stick_end")
        offset = jnp.array([0.05, 0.0, 0.0])
        container, container_init = handle + offset, obj_init + offset
        tcp_to_stick = jnp.linalg.norm(stick - v.tcp_center)
        handle_to_target = jnp.linalg.norm(handle - target)
        yz = jnp.array([1.0, 1.0, 2.0])
        stick_in_place = R.tolerance(
            jnp.linalg.norm((stick - container) * yz),
            bounds=(0, tr),
            margin=jnp.linalg.norm((stick_init - container_init) * yz),
            sigmoid="long_tail",
        )
        stick_in_place_2 = R.tolerance(
            jnp.linalg.norm(stick - target),
            bounds=(0, tr),
            margin=jnp.linalg.norm(stick_init - target),
            sigmoid="long_tail",
        )
        container_in_place = R.tolerance(
            jnp.linalg.norm(container - target),
            bounds=(0, tr),
            margin=jnp.linalg.norm(obj_init - target),
            sigmoid="long_tail",
        )
        # the base caging reward (about obj_init_pos, the container's start)
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            stick,
            obj_radius=0.014,
            pad_success_thresh=0.05,
            object_reach_radius=0.01,
            xz_thresh=0.01,
            high_density=True,
        )
        lifted = (tcp_to_stick < 0.02) & (tcp_opened > 0) & (stick[2] - 0.01 > stick_init[2])
        grasped = jnp.where(lifted, 1.0, grasped)
        both = R.hamacher_product(grasped, stick_in_place)
        inserted = self._inserted(handle, end_of_stick)
        reward = first(
            [lifted & inserted & (handle_to_target <= 0.12), lifted & inserted, lifted],
            [
                10.0,
                1.0 + both + 5.0 + 2.0 * stick_in_place_2 + 1.0 * container_in_place,
                1.0 + both + 5.0 * stick_in_place,
            ],
            both,
        )
        grasp_success = v.touching("objGeom") & (tcp_opened > 0) & (stick[2] - 0.02 > obj_init[2])
        return reward, dict(
            success=(handle_to_target <= 0.12) & inserted,
            near_object=tcp_to_stick <= 0.03,
            grasp_success=grasp_success,
            grasp_reward=grasped,
            in_place_reward=stick_in_place,
            obj_to_target=handle_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        stick = obs[4:7] + jnp.array([-0.015, 0.0, 0.03])
        thermos = obs[11:14] + jnp.array([-0.015, 0.0, 0.03])
        goal = obs[-3:] + jnp.array([-0.05, 0.0, 0.0])
        to = first(
            [
                jnp.abs(stick[0] - thermos[0]) <= 0.04,  # stick in the handle: pull
                jnp.linalg.norm(hand[:2] - stick[:2]) > 0.02,
                jnp.abs(hand[2] - stick[2]) > 0.02,
                jnp.abs(stick[1] - thermos[1]) > 0.02,
                jnp.abs(stick[2] - thermos[2]) > 0.02,
            ],
            [
                goal,
                stick + jnp.array([0.0, 0.0, 0.1]),
                stick,
                jnp.stack([stick[0], thermos[1], stick[2]]),
                jnp.stack([stick[0], thermos[1], thermos[2]]),
            ],
            thermos,
        )
        grab = jnp.where(
            (jnp.linalg.norm(hand[:2] - stick[:2]) > 0.02) | (jnp.abs(hand[2] - stick[2]) > 0.1), -1.0, 0.7
        )
        return action(move(hand, to, p=25.0), grab)
