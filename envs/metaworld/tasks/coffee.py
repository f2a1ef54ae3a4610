"""coffee-button-v3, coffee-pull-v3, coffee-push-v3: the coffee machine and its mug
(SawyerCoffeeButtonEnvV3, SawyerCoffeePullEnvV3, SawyerCoffeePushEnvV3 and their
scripted policies).

Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
mj_resetData), so the observed second pass runs on a model the first pass already edited:
each reset here applies those model edits first, then replays reset_model.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, set_obj_xyz

# The mug's free joint comes first in this model, so these envs' _set_obj_xyz writes
# qpos[0:3] (the mug) but zeroes qvel[9:15] (arm dofs, not the mug's): kept as upstream.
_MUG_QPOS, _MUG_QVEL = slice(0, 3), slice(9, 15)


class _CoffeeTask(Task):
    xml = "sawyer_xyz/sawyer_coffee.xml"
    hand_init_pos = (0.0, 0.4, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)


@register
class CoffeeButton(_CoffeeTask):
    name = "coffee-button-v3"
    max_dist = 0.03
    reset_low = (-0.1, 0.8, -0.001)
    reset_high = (0.1, 0.9, 0.001)
    goal_low = tuple(np.array(reset_low) + np.array([-0.001, -0.22 + max_dist, 0.299]))
    goal_high = tuple(np.array(reset_high) + np.array([0.001, -0.22 + max_dist, 0.301]))

    def reset(self, sim, rv):
        sim = sim.set_body_pos("coffee_machine", rv)  # the first reset_model pass's edit
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("coffee_machine", rv)
        sim = set_obj_xyz(sim, rv + np.array([0.0, -0.22, 0.0]), _MUG_QPOS, _MUG_QVEL)
        target = (rv + np.array([0.0, -0.22, 0.3])) + np.array([0.0, self.max_dist, 0.0])
        return sim, dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp)

    def objects(self, v):
        return v.site_pos("buttonStart"), jnp.array([1.0, 0.0, 0.0, 0.0])

    def evaluate(self, v, c, obs, act):
        obj = obs[4:7]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        tcp_to_obj_init = jnp.linalg.norm(obj - c["init_tcp"])  # current button, as upstream
        obj_to_target = jnp.abs(c["target_pos"][1] - obj[1])
        near = R.tolerance(tcp_to_obj, bounds=(0, 0.05), margin=tcp_to_obj_init, sigmoid="long_tail")
        pressed = R.tolerance(obj_to_target, bounds=(0, 0.005), margin=self.max_dist, sigmoid="long_tail")
        reward = 2 * R.hamacher_product(jnp.maximum(obs[3], 0.0), near)
        reward = jnp.where(tcp_to_obj <= 0.05, reward + 8 * pressed, reward)
        return reward, dict(
            success=obj_to_target <= 0.02,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=obs[3] > 0,
            grasp_reward=near,
            in_place_reward=pressed,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        button = obs[4:7] + jnp.array([0.0, 0.0, -0.07])
        xz = jnp.array([0, 2])
        to = jnp.where(
            jnp.linalg.norm(hand[xz] - button[xz]) > 0.02,
            jnp.stack([button[0], hand[1], button[2]]),
            button + jnp.array([0.0, 0.2, 0.0]),
        )
        return action(move(hand, to, p=10.0), -1.0)


class _MugTask(_CoffeeTask):
    touch_geoms = ("mug",)
    machine_from_goal = False  # push: the machine sits behind the goal; pull: behind the mug

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the mug and its goal are closer than 15 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.15

    def _edits(self, sim, rv):
        mug, goal = rv[:3], rv[3:]
        sim = sim.set_body_pos("coffee_machine", (goal if self.machine_from_goal else mug) + np.array([0.0, 0.22, 0.0]))
        return sim.set_site_pos("mug_goal", goal)

    def reset(self, sim, rv):
        sim = self._edits(sim, rv)
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        mug, goal = rv[:3], rv[3:]
        sim = set_obj_xyz(sim, mug, _MUG_QPOS, _MUG_QVEL)
        sim = self._edits(sim, rv)  # after the last mj_forward, as upstream
        return sim, dict(target_pos=goal, obj_init_pos=mug, init_tcp=init_tcp)

    def objects(self, v):
        return v.body_pos("obj"), self.geom_quat(v, "mug")

    def evaluate(self, v, c, obs, act):
        obj, target = obs[4:7], c["target_pos"]
        scale = jnp.array([2.0, 2.0, 1.0])  # x-y errors count double
        target_to_obj = jnp.linalg.norm((obj - target) * scale)
        target_to_obj_init = jnp.linalg.norm((c["obj_init_pos"] - target) * scale)
        in_place = R.tolerance(target_to_obj, bounds=(0, 0.05), margin=target_to_obj_init, sigmoid="long_tail")
        tcp_opened = obs[3]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            obj_radius=0.02,
            pad_success_thresh=0.05,
            object_reach_radius=0.04,
            xz_thresh=0.05,
            desired_gripper_effort=0.7,
            medium_density=True,
        )
        reward = R.hamacher_product(grasped, in_place)
        reward = jnp.where((tcp_to_obj < 0.04) & (tcp_opened > 0), reward + 1.0 + 5.0 * in_place, reward)
        reward = jnp.where(target_to_obj < 0.05, 10.0, reward)
        obj_to_target = jnp.linalg.norm(obj - target)  # unscaled
        return reward, dict(
            success=obj_to_target <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=v.touching("mug") & (tcp_opened > 0),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def _mug_far(self, hand, mug):
        """The grab test both policies share: open unless at the mug's handle height."""
        m = mug + jnp.array([0.01, 0.0, 0.05])
        return (jnp.linalg.norm(hand[:2] - m[:2]) > 0.06) | (jnp.abs(hand[2] - m[2]) > 0.1)


@register
class CoffeePull(_MugTask):
    name = "coffee-pull-v3"
    reset_low = (-0.05, 0.7, -0.001, -0.1, 0.55, -0.001)
    reset_high = (0.05, 0.75, 0.001, 0.1, 0.65, 0.001)
    goal_low = (-0.1, 0.55, -0.001)
    goal_high = (0.1, 0.65, 0.001)

    def expert(self, obs):
        hand, mug = obs[:3], obs[4:7]
        m = mug + jnp.array([-0.005, 0.0, 0.05])
        to = first(
            [jnp.linalg.norm(hand[:2] - m[:2]) > 0.06, jnp.abs(hand[2] - m[2]) > 0.02],
            [m + jnp.array([0.0, 0.0, 0.15]), m],
            obs[-3:],
        )
        return action(move(hand, to, p=10.0), jnp.where(self._mug_far(hand, mug), -1.0, 0.7))


@register
class CoffeePush(_MugTask):
    name = "coffee-push-v3"
    machine_from_goal = True
    reset_low = (-0.1, 0.55, -0.001, -0.05, 0.7, -0.001)
    reset_high = (0.1, 0.65, 0.001, 0.05, 0.75, 0.001)
    goal_low = (-0.05, 0.7, -0.001)
    goal_high = (0.05, 0.75, 0.001)

    def expert(self, obs):
        hand, mug = obs[:3], obs[4:7]
        m = mug + jnp.array([0.01, 0.0, 0.05])
        to = first(
            [jnp.linalg.norm(hand[:2] - m[:2]) > 0.06, jnp.abs(hand[2] - m[2]) > 0.02],
            [m + jnp.array([0.0, 0.0, 0.2]), m],
            jnp.stack([obs[-3], obs[-2], 0.1]),
        )
        return action(move(hand, to, p=10.0), jnp.where(self._mug_far(hand, mug), -1.0, 0.5))
