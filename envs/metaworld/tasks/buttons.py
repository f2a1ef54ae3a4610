"""button-press-topdown-v3, button-press-topdown-wall-v3, button-press-v3,
button-press-wall-v3: a button on a slide joint in a box placed by the task variation
(SawyerButtonPress*EnvV3 and their scripted policies).

Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
mj_resetData), so the observed second pass runs on a model the first pass already edited:
each reset here applies those model edits first, then replays reset_model.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, isclose, move, set_obj_xyz

# These envs store hand_init_pos as float32, so the mocap target is the float32 value.
_HAND_INIT = tuple(float(x) for x in np.array([0, 0.4, 0.2], np.float32))


class _ButtonTask(Task):
    hand_init_pos = _HAND_INIT
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    goal_low = hand_low  # goal_space is the hand box
    goal_high = hand_high
    axis = 2  # the axis the button travels along
    button_offset = (0.0, 0.0, 0.193)  # _get_pos_objects: button body + this
    success_dist = 0.0

    def _edits(self, sim, rv):
        return sim.set_body_pos("box", rv)

    def objects(self, v):
        return v.body_pos("button") + jnp.asarray(self.button_offset), v.body_quat("button")

    def _consts(self, sim, rv, init_tcp):
        v = sim.view()
        target = v.site_pos("hole")
        # _obj_to_target_init: hole vs buttonStart along the travel axis
        init = abs(target[self.axis] - v.site_pos("buttonStart")[self.axis])
        return dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp, obj_to_target_init=init)

    def _terms(self, v, c, obs, near_bound):
        obj = obs[4:7]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        # upstream measures the margin from the *current* button to the initial tcp
        tcp_to_obj_init = jnp.linalg.norm(obj - c["init_tcp"])
        obj_to_target = jnp.abs(c["target_pos"][self.axis] - obj[self.axis])
        near = R.tolerance(tcp_to_obj, bounds=(0, near_bound), margin=tcp_to_obj_init, sigmoid="long_tail")
        pressed = R.tolerance(obj_to_target, bounds=(0, 0.005), margin=c["obj_to_target_init"], sigmoid="long_tail")
        return tcp_to_obj, obj_to_target, near, pressed

    def _info(self, obs, reward, tcp_to_obj, obj_to_target, near, pressed):
        return reward, dict(
            success=obj_to_target <= self.success_dist,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=obs[3] > 0,
            grasp_reward=near,
            in_place_reward=pressed,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )


class _Topdown(_ButtonTask):
    reset_low = (-0.1, 0.8, 0.115)
    reset_high = (0.1, 0.9, 0.115)
    success_dist = 0.024
    grab = 1.0
    approach_offset = (0.0, 0.0, 0.0)

    def reset(self, sim, rv):
        sim = self._edits(sim, rv)
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("box", rv)
        sim = sim.forward()
        return sim, self._consts(sim, rv, init_tcp)

    def _closed(self, obs):
        raise NotImplementedError

    def evaluate(self, v, c, obs, act):
        tcp_to_obj, obj_to_target, near, pressed = self._terms(v, c, obs, 0.01)
        reward = 5 * R.hamacher_product(self._closed(obs), near)
        reward = jnp.where(tcp_to_obj <= 0.03, reward + 5 * pressed, reward)
        return self._info(obs, reward, tcp_to_obj, obj_to_target, near, pressed)

    def expert(self, obs):
        hand = obs[:3]
        button = obs[4:7] + jnp.asarray(self.approach_offset)
        to = jnp.where(jnp.linalg.norm(hand[:2] - button[:2]) > 0.04, button + jnp.array([0.0, 0.0, 0.1]), button)
        return action(move(hand, to, p=25.0), self.grab)


@register
class ButtonPressTopdown(_Topdown):
    name = "button-press-topdown-v3"
    xml = "sawyer_xyz/sawyer_button_press_topdown.xml"

    def _closed(self, obs):
        return 1 - obs[3]  # called tcp_closed upstream, though obs[3] is the opening


@register
class ButtonPressTopdownWall(_Topdown):
    name = "button-press-topdown-wall-v3"
    xml = "sawyer_xyz/sawyer_button_press_topdown_wall.xml"
    grab = -1.0
    approach_offset = (0.0, -0.06, 0.0)

    def _closed(self, obs):
        return jnp.maximum(obs[3], 0.0)


class _Side(_ButtonTask):
    axis = 1
    button_offset = (0.0, -0.193, 0.0)

    def reset(self, sim, rv):
        sim = self._edits(sim, rv)
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("box", rv)
        sim = set_obj_xyz(sim, 0.0, 9, 9)  # the button joint at rest, then mj_forward
        return sim, self._consts(sim, rv, init_tcp)


@register
class ButtonPress(_Side):
    name = "button-press-v3"
    xml = "sawyer_xyz/sawyer_button_press.xml"
    reset_low = (-0.1, 0.85, 0.115)
    reset_high = (0.1, 0.9, 0.115)
    success_dist = 0.02

    def evaluate(self, v, c, obs, act):
        tcp_to_obj, obj_to_target, near, pressed = self._terms(v, c, obs, 0.05)
        reward = 2 * R.hamacher_product(jnp.maximum(obs[3], 0.0), near)
        reward = jnp.where(tcp_to_obj <= 0.05, reward + 8 * pressed, reward)
        return self._info(obs, reward, tcp_to_obj, obj_to_target, near, pressed)

    def expert(self, obs):
        hand = obs[:3]
        button = obs[4:7] + jnp.array([0.0, 0.0, -0.07])
        aligned = jnp.all(isclose(hand[jnp.array([0, 2])], button[jnp.array([0, 2])], atol=0.02))
        # not aligned in x-z: line up 10 cm in front; aligned: push 2 cm past the button
        to = jnp.where(aligned, button.at[1].add(0.02), button.at[1].set(hand[1] - 0.1))
        return action(move(hand, to, p=25.0), 0.0)


@register
class ButtonPressWall(_Side):
    name = "button-press-wall-v3"
    xml = "sawyer_xyz/sawyer_button_press_wall.xml"
    reset_low = (-0.05, 0.85, 0.1149)
    reset_high = (0.05, 0.9, 0.1151)
    success_dist = 0.03

    def evaluate(self, v, c, obs, act):
        tcp_to_obj, obj_to_target, near, pressed = self._terms(v, c, obs, 0.01)
        far = 2 * R.hamacher_product((1 - obs[3]) / 2.0, near)
        close = 2 + 2 * (1 + obs[3]) + 4 * pressed**2
        reward = jnp.where(tcp_to_obj > 0.07, far, close)
        return self._info(obs, reward, tcp_to_obj, obj_to_target, near, pressed)

    def expert(self, obs):
        hand = obs[:3]
        button = obs[4:7] + jnp.array([0.0, 0.0, 0.04])
        conds = [jnp.abs(hand[0] - button[0]) > 0.02, button[1] - hand[1] > 0.09, jnp.abs(hand[2] - button[2]) > 0.02]
        to = first(
            conds,
            [
                jnp.stack([button[0], hand[1], 0.3]),
                jnp.stack([button[0], button[1], 0.3]),
                button + jnp.array([0.0, -0.05, 0.0]),
            ],
            button + jnp.array([0.0, -0.02, 0.0]),
        )
        grab = jnp.where(conds[0] | conds[1] | conds[2], 1.0, -1.0)
        return action(move(hand, to, p=15.0), grab)
