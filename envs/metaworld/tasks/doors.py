"""door-open-v3, door-close-v3 (a hinged door with a handle) and door-lock-v3,
door-unlock-v3 (a door with a rotating lock knob): SawyerDoorEnvV3, SawyerDoorCloseEnvV3,
SawyerDoorLockEnvV3, SawyerDoorUnlockEnvV3 and their scripted policies.

Upstream's reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
mj_resetData), so the model edits of the first run are already in place while the second
run resets the hand. Every reset here starts by making those edits (`_first_run_edits`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, put

TARGET_RADIUS = 0.05


def f32(*xs):
    """Values as float32 arrays hold them (upstream's init_config arrays are often float32)."""
    return tuple(float(np.float32(x)) for x in xs)


def _set_hinge(sim, qadr, dadr, angle):
    """The door tasks' _set_obj_xyz: one joint at `angle`, its velocity 0, then mj_forward."""
    xp = sim.xp
    return sim.set_state(put(xp, sim.qpos, qadr, angle), put(xp, sim.qvel, dadr, 0.0))


def _floor_funnel(hand, centre, threshold):
    """The 3D funnel of the door/box rewards: 1 while the hand is above a log-shaped floor
    around `centre`, then a long-tail fall-off with the depth below it."""
    radius = jnp.linalg.norm(hand[:2] - centre[:2])
    safe = jnp.maximum(radius - threshold, 1e-30)  # the log branch is unused where <= 0
    floor = jnp.where(radius <= threshold, 0.0, 0.04 * jnp.log(safe) + 0.4)
    below = R.tolerance(floor - hand[2], bounds=(0.0, 0.01), margin=floor / 2.0, sigmoid="long_tail")
    return jnp.where(hand[2] >= floor, 1.0, below)


class _DoorPull(Task):
    xml = "sawyer_xyz/sawyer_door_pull.xml"
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (0.0, 0.85, 0.15)
    reset_high = (0.1, 0.95, 0.15)
    goal_offset = (0.0, 0.0, 0.0)  # _target_pos = rand_vec + goal_offset
    door_angle = 0.0  # the hinge angle the reset leaves the door at

    def objects(self, v):
        return v.geom_pos("handle"), self.geom_quat(v, "handle")

    def reset(self, sim, rv):
        xp = sim.xp
        target = rv + xp.asarray(self.goal_offset)
        sim = sim.set_body_pos("door", rv).set_site_pos("goal", target)  # _first_run_edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("door", rv).set_site_pos("goal", target)
        ix = self.index
        sim = _set_hinge(sim, ix.joint_qpos["doorjoint"], ix.joint_dof["doorjoint"], self.door_angle)
        return sim, dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp)


@register
class DoorOpen(_DoorPull):
    name = "door-open-v3"
    hand_init_pos = (0.0, 0.6, 0.2)
    goal_low = (-0.3, 0.4, 0.1499)
    goal_high = (-0.2, 0.5, 0.1501)
    goal_offset = (-0.3, -0.45, 0.0)
    door_angle = 0.0

    def evaluate(self, v, c, obs, act):
        theta = v.joint_qpos("doorjoint")
        grab = (jnp.clip(act[3], -1, 1) + 1.0) / 2.0
        hand, door = obs[:3], obs[4:7] + jnp.array([-0.05, 0.0, 0.0])
        threshold = 0.12
        above_floor = _floor_funnel(hand, door, threshold)
        in_place = R.tolerance(
            jnp.linalg.norm(hand - door - jnp.array([0.05, 0.03, -0.01])),
            bounds=(0, threshold / 2.0),
            margin=0.5,
            sigmoid="long_tail",
        )
        ready = R.hamacher_product(above_floor, in_place)
        # door_angle = -theta; 0.2 for trying at all, 0.8 for opening it fully
        opened = 0.2 * (theta < -np.pi / 90.0) + 0.8 * R.tolerance(
            np.pi / 2.0 + np.pi / 6 - (-theta), bounds=(0, 0.5), margin=np.pi / 3.0, sigmoid="long_tail"
        )
        reward = 2.0 * R.hamacher_product(ready, grab) + 8.0 * opened
        success = jnp.abs(obs[4] - c["target_pos"][0]) <= 0.08
        reward = jnp.where(success, 10.0, reward)
        return reward, dict(
            success=success,
            near_object=ready,
            grasp_success=grab >= 0.5,
            grasp_reward=grab,
            in_place_reward=opened,
            obj_to_target=0.0,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, door = obs[:3], obs[4:7] - jnp.array([0.05, 0.0, 0.0])
        to = first(
            [jnp.linalg.norm(hand[:2] - door[:2]) > 0.12, jnp.abs(hand[2] - door[2]) > 0.04],
            [door + jnp.array([0.06, 0.02, 0.2]), door + jnp.array([0.06, 0.02, 0.0])],
            door,
        )
        return action(move(hand, to, p=25.0), 1.0)


@register
class DoorClose(_DoorPull):
    name = "door-close-v3"
    hand_init_pos = f32(-0.5, 0.6, 0.2)
    goal_low = (0.2, 0.65, 0.1499)
    goal_high = (0.3, 0.75, 0.1501)
    goal_offset = (0.2, -0.2, 0.0)
    door_angle = -1.5708  # the door starts open

    def evaluate(self, v, c, obs, act):
        target, obj = c["target_pos"], obs[4:7]
        tcp_to_target = jnp.linalg.norm(v.tcp_center - target)
        obj_to_target = jnp.linalg.norm(obj - target)
        in_place = R.tolerance(
            obj_to_target,
            bounds=(0, TARGET_RADIUS),
            margin=jnp.linalg.norm(c["obj_init_pos"] - target),
            sigmoid="gaussian",
        )
        hand_margin = jnp.linalg.norm(jnp.asarray(self.hand_init_pos) - obj) + 0.1
        hand_in_place = R.tolerance(
            tcp_to_target, bounds=(0, 0.25 * TARGET_RADIUS), margin=hand_margin, sigmoid="gaussian"
        )
        reward = 3 * hand_in_place + 6 * in_place
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        return reward, dict(
            success=obj_to_target <= 0.08,
            near_object=0.0,
            grasp_success=1.0,
            grasp_reward=1.0,
            in_place_reward=hand_in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, goal = obs[:3], obs[-3:]
        door = obs[4:7] + jnp.array([0.05, 0.12, 0.1])
        right_of = hand[0] > door[0]
        to = first(
            [
                right_of & (hand[2] < door[2] + 0.2),  # rise above the handle
                right_of,  # then over it in x-y
                jnp.abs(hand[2] - door[2]) > 0.04,
            ],  # onto its outer edge
            [
                jnp.stack([hand[0], hand[1], door[2] + 0.25]),
                jnp.stack([door[0] - 0.02, door[1], hand[2]]),
                door + jnp.array([-0.02, 0.0, 0.0]),
            ],
            goal,
        )  # push it shut
        return action(move(hand, to, p=25.0), 1.0)


class _DoorLockBase(Task):
    xml = "sawyer_xyz/sawyer_door_lock.xml"
    hand_init_pos = f32(0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, -0.15)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.1, 0.8, 0.15)
    reset_high = (0.1, 0.85, 0.15)
    lock_length = 0.1
    start_site = ""

    def objects(self, v):
        return v.site_pos(self.start_site), v.body_quat("door_link")


@register
class DoorLock(_DoorLockBase):
    name = "door-lock-v3"
    goal_low = (-0.5, 0.40, -0.15)
    goal_high = (0.5, 1.0, 0.5)
    start_site = "lockStartLock"

    def reset(self, sim, rv):
        xp = sim.xp
        sim = sim.set_body_pos("door", rv)  # _first_run_edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("door", rv)
        # frame_skip bare mj_steps (ctrl still the hand reset's [-1, 1]), no forward after
        sim = sim.simulate(xp.array([-1.0, 1.0]))
        lock = sim.view().body_pos("lock_link")
        return sim, dict(target_pos=lock + xp.array([0.0, -0.04, -0.1]), init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj = obs[4:7]
        tcp = v.body_pos("leftpad")
        scale = jnp.array([0.25, 1.0, 0.5])
        tcp_to_obj = jnp.linalg.norm((obj - tcp) * scale)
        # upstream's init_left_pad is get_body_com("leftpad") taken in __init__: a live view
        # of data.xpos, so it is the current pad position and this equals tcp_to_obj
        tcp_to_obj_init = jnp.linalg.norm((obj - v.body_pos("leftpad")) * scale)
        obj_to_target = jnp.abs(c["target_pos"][2] - obj[2])
        tcp_opened = jnp.maximum(obs[3], 0.0)
        near_lock = R.tolerance(tcp_to_obj, bounds=(0, 0.01), margin=tcp_to_obj_init, sigmoid="long_tail")
        lock_pressed = R.tolerance(obj_to_target, bounds=(0, 0.005), margin=self.lock_length, sigmoid="long_tail")
        reward = 2 * R.hamacher_product(tcp_opened, near_lock) + 8 * lock_pressed
        return reward, dict(
            success=obj_to_target <= 0.02,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=obs[3] > 0,
            grasp_reward=near_lock,
            in_place_reward=lock_pressed,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        lock = obs[4:7] + jnp.array([-0.02, -0.02, 0.0])
        far = jnp.linalg.norm(hand[:2] - lock[:2]) > 0.02
        to = first(
            [far & (hand[2] < 0.25), far, jnp.abs(hand[2] - lock[2]) > 0.02],
            [hand + jnp.array([0.0, -0.1, 0.1]), lock + jnp.array([0.0, 0.0, 0.3]), lock],
            lock + jnp.array([-0.1, 0.0, -0.1]),
        )
        return action(move(hand, to, p=25.0), -1.0)


@register
class DoorUnlock(_DoorLockBase):
    name = "door-unlock-v3"
    goal_low = (0.0, 0.64, 0.2100)
    goal_high = (0.2, 0.7, 0.2111)
    start_site = "lockStartUnlock"

    def reset(self, sim, rv):
        xp = sim.xp
        sim = sim.set_body_pos("door", rv)  # _first_run_edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("door", rv)
        sim = _set_hinge(sim, 9, 9, 1.5708)  # the lock starts turned (qpos[9], qvel[9])
        lock = sim.view().body_pos("lock_link")
        return sim, dict(target_pos=lock + xp.array([0.1, -0.04, 0.0]), init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        gripper, lock = obs[:3], obs[4:7]
        offset = jnp.array([0.0, 0.055, 0.07])  # track the gripper's shoulder, not the fingers
        scale = jnp.array([0.25, 1.0, 0.5])
        shoulder_to_lock = jnp.linalg.norm((gripper + offset - lock) * scale)
        # upstream's obj_init_pos is data.body("lock_link").xpos, a live view: the current
        # lock position, not the one at reset
        shoulder_to_lock_init = (c["init_tcp"] + offset - v.body_pos("lock_link")) * scale
        ready = R.tolerance(
            shoulder_to_lock, bounds=(0, 0.02), margin=jnp.linalg.norm(shoulder_to_lock_init), sigmoid="long_tail"
        )
        obj_to_target = jnp.abs(c["target_pos"][0] - lock[0])
        pushed = R.tolerance(obj_to_target, bounds=(0, 0.005), margin=self.lock_length, sigmoid="long_tail")
        reward = 2 * ready + 8 * pushed
        return reward, dict(
            success=obj_to_target <= 0.02,
            near_object=shoulder_to_lock <= 0.05,
            grasp_success=obs[3] > 0,
            grasp_reward=ready,
            in_place_reward=pushed,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        lock = obs[4:7] + jnp.array([-0.04, -0.02, -0.03])
        far = jnp.linalg.norm(hand[:2] - lock[:2]) > 0.02
        to = first(
            [far & (hand[2] > 0.15), far],
            [hand + jnp.array([0.0, -0.1, -0.1]), lock],
            lock + jnp.array([0.1, 0.0, 0.01]),
        )
        return action(move(hand, to, p=25.0), 1.0)
