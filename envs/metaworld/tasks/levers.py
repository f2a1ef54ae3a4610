"""lever-pull-v3, dial-turn-v3: a hinged lever to raise and a knob to turn
(SawyerLeverPullEnvV3, SawyerDialTurnEnvV3 and their scripted policies).

Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
mj_resetData), so the observed second pass runs on a model the first pass already edited:
each reset here applies those model edits first, then replays reset_model.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move


def _f32(*xs):
    """A position upstream stores as float32 (the mocap target is that value)."""
    return tuple(float(x) for x in np.array(xs, np.float32))


@register
class LeverPull(Task):
    name = "lever-pull-v3"
    xml = "sawyer_xyz/sawyer_lever_pull.xml"
    hand_init_pos = _f32(0, 0.4, 0.2)
    hand_low = (-0.5, 0.40, -0.15)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.1, 0.7, 0.0)
    reset_high = (0.1, 0.8, 0.0)
    goal_low = hand_low
    goal_high = hand_high
    lever_radius = 0.2

    def _edits(self, sim, rv):
        target = rv + np.array([0.12, 0.0, 0.25 + self.lever_radius])
        return sim.set_body_pos("lever", rv).set_site_pos("goal", target), target

    def reset(self, sim, rv):
        sim, _ = self._edits(sim, rv)
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        # no mj_forward after these edits (a no-op by now, the first pass made them)
        sim, target = self._edits(sim, rv)
        lever_init = rv + np.array([0.12, -self.lever_radius, 0.25])
        return sim, dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp, lever_pos_init=lever_init)

    def objects(self, v):
        return v.site_pos("leverStart"), self.geom_quat(v, "objGeom")

    def evaluate(self, v, c, obs, act):
        gripper, lever = obs[:3], obs[4:7]
        # the shoulder (below the fingers) should get under the lever; y error counts less
        scale = jnp.array([4.0, 1.0, 4.0])
        offset = jnp.array([0.0, 0.055, 0.07])
        shoulder_to_lever = jnp.linalg.norm((gripper + offset - lever) * scale)
        shoulder_to_lever_init = jnp.linalg.norm((c["init_tcp"] + offset - c["lever_pos_init"]) * scale)
        ready = R.tolerance(shoulder_to_lever, bounds=(0, 0.02), margin=shoulder_to_lever_init, sigmoid="long_tail")
        lever_error = jnp.abs(-v.joint_qpos("LeverAxis") - np.pi / 2.0)
        engagement = R.tolerance(
            lever_error, bounds=(0, np.pi / 48.0), margin=(np.pi / 2.0) - (np.pi / 12.0), sigmoid="long_tail"
        )
        target = c["target_pos"]
        in_place = R.tolerance(
            jnp.linalg.norm(lever - target),
            bounds=(0, 0.04),
            margin=jnp.linalg.norm(c["lever_pos_init"] - target),
            sigmoid="long_tail",
        )
        reward = 10.0 * R.hamacher_product(ready, in_place)
        return reward, dict(
            success=lever_error <= np.pi / 24,
            near_object=shoulder_to_lever < 0.03,
            grasp_success=ready > 0.9,
            grasp_reward=ready,
            in_place_reward=engagement,
            obj_to_target=shoulder_to_lever,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        lever = obs[4:7] + jnp.array([0.0, -0.055, 0.0])
        to = first(
            [jnp.linalg.norm(hand[:2] - lever[:2]) > 0.02, jnp.abs(hand[2] - lever[2]) > 0.02],
            [lever + jnp.array([0.0, 0.0, -0.1]), lever],
            lever + jnp.array([0.0, 0.08, 0.02]),
        )
        return action(move(hand, to, p=25.0), 1.0)


@register
class DialTurn(Task):
    name = "dial-turn-v3"
    xml = "sawyer_xyz/sawyer_dial.xml"
    hand_init_pos = _f32(0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.1, 0.7, 0.0)
    reset_high = (0.1, 0.8, 0.0)
    goal_low = (-0.1, 0.73, 0.0299)
    goal_high = (0.1, 0.83, 0.0301)
    radius = 0.07  # TARGET_RADIUS
    push_offset = (0.05, 0.02, 0.09)

    @staticmethod
    def _knob(v):
        """_get_pos_objects: a point 5 cm out from the dial centre at the knob's angle."""
        xp = v.xp
        angle = v.joint_qpos("knob_Joint_1")
        offset = xp.stack([xp.sin(angle), -xp.cos(angle), xp.zeros_like(angle)]) * 0.05
        return v.body_pos("dial") + offset

    def reset(self, sim, rv):
        obj_init = rv[:3]
        target = rv.copy() + np.array([0, 0.03, 0.03])
        sim = sim.set_body_pos("dial", obj_init).set_site_pos("goal", target)  # first pass's edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("dial", obj_init)
        # no mj_forward since the hand reset: the dial's data position is from its last step
        push = self._knob(sim.view()) + np.array(self.push_offset)
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj_init, init_tcp=init_tcp, dial_push_position=push)

    def objects(self, v):
        return self._knob(v), v.body_quat("dial")

    def evaluate(self, v, c, obs, act):
        obj = self._knob(v)
        push = obj + jnp.asarray(self.push_offset)
        target = c["target_pos"]
        target_to_obj = jnp.linalg.norm(obj - target)
        target_to_obj_init = jnp.linalg.norm(c["dial_push_position"] - target)
        in_place = R.tolerance(
            target_to_obj,
            bounds=(0, self.radius),
            margin=jnp.abs(target_to_obj_init - self.radius),
            sigmoid="long_tail",
        )
        reach_radius = 0.005
        tcp_to_obj = jnp.linalg.norm(push - v.tcp_center)
        tcp_to_obj_init = jnp.linalg.norm(c["dial_push_position"] - c["init_tcp"])
        reach = R.tolerance(
            tcp_to_obj, bounds=(0, reach_radius), margin=jnp.abs(tcp_to_obj_init - reach_radius), sigmoid="gaussian"
        )
        closed = jnp.minimum(jnp.maximum(0, act[-1]), 1)
        reach = R.hamacher_product(reach, closed)
        reward = 10 * R.hamacher_product(reach, in_place)
        return reward, dict(
            success=target_to_obj <= self.radius,
            near_object=tcp_to_obj <= 0.01,
            grasp_success=1.0,
            grasp_reward=reach,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        dial = obs[4:7] + jnp.array(self.push_offset)
        to = first(
            [jnp.linalg.norm(hand[:2] - dial[:2]) > 0.02, jnp.abs(hand[2] - dial[2]) > 0.02],
            [jnp.stack([dial[0], dial[1], 0.2]), dial],
            dial + jnp.array([-0.05, 0.005, 0.0]),
        )
        return action(move(hand, to, p=10.0), 1.0)
