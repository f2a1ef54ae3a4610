"""handle-press-side-v3, handle-press-v3, handle-pull-side-v3, handle-pull-v3: a handle
on a slide joint in a box placed by the task variation (SawyerHandle*EnvV3 and their
scripted policies).

Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
mj_resetData), so the observed second pass runs on a model the first pass already edited:
each reset here applies those model edits first, then replays reset_model.
"""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, set_obj_xyz


class _HandleTask(Task):
    hand_init_pos = (0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    handle_qpos = 0.0  # where reset puts the handle joint (qpos[9])

    def objects(self, v):
        return v.site_pos(self.handle_site), jnp.zeros(4)

    def _reset(self, sim, rv):
        sim = sim.set_body_pos("box", rv)  # the first reset_model pass's edit
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("box", rv)
        sim = set_obj_xyz(sim, self.handle_qpos, 9, 9)
        return sim, sim.view(), init_tcp


class _Press(_HandleTask):
    """The press tasks: push the handle down to the goalPress site (TARGET_RADIUS 0.02)."""

    radius = 0.02
    handle_site = "handleStart"
    handle_qpos = -0.001
    grab = 1.0
    approach_offset = (0.0, 0.0, 0.0)

    def reset(self, sim, rv):
        sim, v, init_tcp = self._reset(sim, rv)
        return sim, dict(
            target_pos=v.site_pos("goalPress"),
            obj_init_pos=rv,
            init_tcp=init_tcp,
            handle_init_pos=v.site_pos("handleStart"),
        )

    def evaluate(self, v, c, obs, act):
        obj, tcp, target = v.site_pos("handleStart"), v.tcp_center, c["target_pos"]
        handle_init = c["handle_init_pos"]
        target_to_obj = jnp.abs(obj[2] - target[2])
        target_to_obj_init = jnp.abs(handle_init[2] - target[2])
        in_place = R.tolerance(
            target_to_obj,
            bounds=(0, self.radius),
            margin=jnp.abs(target_to_obj_init - self.radius),
            sigmoid="long_tail",
        )
        handle_radius = 0.02
        tcp_to_obj = jnp.linalg.norm(obj - tcp)
        tcp_to_obj_init = jnp.linalg.norm(handle_init - c["init_tcp"])
        reach = R.tolerance(
            tcp_to_obj, bounds=(0, handle_radius), margin=jnp.abs(tcp_to_obj_init - handle_radius), sigmoid="long_tail"
        )
        reward = jnp.where(target_to_obj <= self.radius, 1.0, R.hamacher_product(reach, in_place)) * 10
        return reward, dict(
            success=target_to_obj <= self.radius,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=1.0,
            grasp_reward=reach,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        handle = obs[4:7] + jnp.asarray(self.approach_offset)
        to = jnp.where(
            jnp.linalg.norm(hand[:2] - handle[:2]) > 0.02,
            handle + jnp.array([0.0, 0.0, 0.2]),
            handle + jnp.array([0.0, 0.0, -0.5]),
        )
        return action(move(hand, to, p=25.0), self.grab)


@register
class HandlePressSide(_Press):
    name = "handle-press-side-v3"
    xml = "sawyer_xyz/sawyer_handle_press_sideways.xml"
    reset_low = (-0.35, 0.65, -0.001)
    reset_high = (-0.25, 0.75, 0.001)
    goal_low = _Press.hand_low
    goal_high = _Press.hand_high


@register
class HandlePress(_Press):
    name = "handle-press-v3"
    xml = "sawyer_xyz/sawyer_handle_press.xml"
    reset_low = (-0.1, 0.8, -0.001)
    reset_high = (0.1, 0.9, 0.001)
    goal_low = (-0.1, 0.55, 0.04)
    goal_high = (0.1, 0.70, 0.08)
    grab = -1.0
    approach_offset = (0.0, -0.02, 0.0)


class _Pull(_HandleTask):
    """The pull tasks: lift the handle to the goalPull site (TARGET_RADIUS 0.05)."""

    radius = 0.05
    handle_qpos = -0.1

    def _evaluate(self, v, c, obs, act, target_to_obj, target_to_obj_init, lift_axis, caging, success):
        obj, obj_init = obs[4:7], c["obj_init_pos"]
        in_place = R.tolerance(target_to_obj, bounds=(0, self.radius), margin=target_to_obj_init, sigmoid="long_tail")
        grasped = R.gripper_caging_reward(
            v, c, act, obj, object_reach_radius=0.01, xz_thresh=0.01, high_density=True, **caging
        )
        reward = R.hamacher_product(grasped, in_place)
        tcp_opened = obs[3]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        # handle-pull compares obj[1] (not obj[2]) with obj_init_pos[2] here, as upstream
        lifted = (tcp_to_obj < 0.035) & (tcp_opened > 0) & (obj[lift_axis] - 0.01 > obj_init[2])
        reward = jnp.where(lifted, reward + 1.0 + 5.0 * in_place, reward)
        reward = jnp.where(target_to_obj < self.radius, 10.0, reward)
        return reward, dict(
            success=target_to_obj <= success,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=(tcp_opened > 0) & (obj[2] - 0.03 > obj_init[2]),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )


@register
class HandlePullSide(_Pull):
    name = "handle-pull-side-v3"
    xml = "sawyer_xyz/sawyer_handle_press_sideways.xml"
    handle_site = "handleCenter"
    reset_low = (-0.35, 0.65, 0.0)
    reset_high = (-0.25, 0.75, 0.0)
    goal_low = _Pull.hand_low
    goal_high = _Pull.hand_high

    def reset(self, sim, rv):
        sim, v, init_tcp = self._reset(sim, rv)
        # obj_init_pos ends up as the handle's centre after the reset, not the box position
        return sim, dict(target_pos=v.site_pos("goalPull"), obj_init_pos=v.site_pos("handleCenter"), init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj, target = obs[4:7], c["target_pos"]
        return self._evaluate(
            v,
            c,
            obs,
            act,
            jnp.linalg.norm(obj - target),
            jnp.linalg.norm(c["obj_init_pos"] - target),
            lift_axis=2,
            caging=dict(pad_success_thresh=0.06, obj_radius=0.032),
            success=0.08,
        )

    def expert(self, obs):
        hand, handle = obs[:3], obs[4:7]
        xy_far = jnp.linalg.norm(hand[:2] - handle[:2]) > 0.04
        to = first(
            [xy_far, jnp.abs(hand[2] - handle[2]) > 0.03],
            [handle + jnp.array([0.0, 0.0, 0.1]), handle],
            handle + jnp.array([0.0, 0.0, 1.0]),
        )
        grab = jnp.where(xy_far | (jnp.abs(hand[2] - handle[2]) > 0.04), 0.0, 0.6)
        return action(move(hand, to, p=25.0), grab)


@register
class HandlePull(_Pull):
    name = "handle-pull-v3"
    xml = "sawyer_xyz/sawyer_handle_press.xml"
    handle_site = "handleRight"
    reset_low = (-0.1, 0.8, -0.001)
    reset_high = (0.1, 0.9, 0.001)
    goal_low = (-0.1, 0.55, 0.04)
    goal_high = (0.1, 0.70, 0.18)

    def reset(self, sim, rv):
        sim, v, init_tcp = self._reset(sim, rv)
        return sim, dict(target_pos=v.site_pos("goalPull"), obj_init_pos=rv, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj, target = obs[4:7], c["target_pos"]
        return self._evaluate(
            v,
            c,
            obs,
            act,
            jnp.abs(target[2] - obj[2]),
            jnp.abs(target[2] - c["obj_init_pos"][2]),
            lift_axis=1,
            caging=dict(pad_success_thresh=0.05, obj_radius=0.022),
            success=self.radius,
        )

    def expert(self, obs):
        hand = obs[:3]
        handle = obs[4:7] + jnp.array([0.0, -0.04, 0.0])
        # the middle branch returns the scalar handle z, which move() broadcasts to x, y, z
        to = first(
            [jnp.linalg.norm(hand[:2] - handle[:2]) > 0.02, jnp.abs(hand[2] - handle[2]) > 0.02],
            [handle, jnp.full(3, handle[2])],
            handle + jnp.array([0.0, 0.0, 0.1]),
        )
        return action(move(hand, to, p=25.0), 1.0)
