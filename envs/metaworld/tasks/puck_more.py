"""One-object tasks beyond reach/push/pick-place: push-back-v3, pick-out-of-hole-v3,
shelf-place-v3, bin-picking-v3, hand-insert-v3, sweep-v3, sweep-into-v3, soccer-v3
(the matching Sawyer*EnvV3 classes and their scripted policies).

Upstream resets call reset_model twice (SawyerXYZEnv.reset, then gymnasium's reset after
mj_resetData), so the hand reset of the call that counts already runs with the model edits
(shelf, goal box) of the episode; the resets below make those edits first for that reason.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, place_object, place_puck, set_obj_xyz

TARGET_RADIUS = 0.05
XZ = np.array([0, 2])
# several envs write their hand start as a float32 array; the mocap target is that value
HAND_INIT_F32 = tuple(float(x) for x in np.float32([0.0, 0.6, 0.2]))


def _far_xy(a, b, d):
    return jnp.linalg.norm(a[:2] - b[:2]) > d


def _pad_caging(v, c, obj, obj_radius, grip_margin, xz_margin, caged=0.95):
    """The _gripper_caging_reward that push-back, sweep, sweep-into and soccer override:
    pads straddling the object in y (caging, then a tighter grip band), tool centre over
    it in x-z; the gripper action itself is unused. Upstream's init_left_pad /
    init_right_pad are live views of data.xpos, i.e. the current pad positions."""
    pad_margin = 0.05
    left, right = v.body_pos("leftpad"), v.body_pos("rightpad")
    d_left, d_right = left[1] - obj[1], obj[1] - right[1]
    right_m = jnp.abs(jnp.abs(obj[1] - right[1]) - pad_margin)
    left_m = jnp.abs(jnp.abs(obj[1] - left[1]) - pad_margin)

    def tol(x, hi, m):
        return R.tolerance(x, bounds=(obj_radius, hi), margin=m, sigmoid="long_tail")

    y_caging = R.hamacher_product(tol(d_right, pad_margin, right_m), tol(d_left, pad_margin, left_m))
    y_gripping = R.hamacher_product(tol(d_right, grip_margin, right_m), tol(d_left, grip_margin, left_m))
    tcp_obj_xz = jnp.linalg.norm(v.tcp_center[XZ] - obj[XZ])
    xz_m = jnp.linalg.norm(c["obj_init_pos"][XZ] - c["init_tcp"][XZ]) - xz_margin
    xz_caging = R.tolerance(tcp_obj_xz, bounds=(0, xz_margin), margin=xz_m, sigmoid="long_tail")
    caging = R.hamacher_product(y_caging, xz_caging)
    gripping = jnp.where(caging > caged, y_gripping, 0.0)
    return (caging + gripping) / 2


def _sweep_reward(v, c, obs, target, grasped):
    """sweep / sweep-into: 2 x caging + 6 x (caging AND in place), 10 on arrival."""
    obj, tcp_opened = obs[4:7], obs[3]
    obj_to_target = jnp.linalg.norm(obj - target)
    tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
    in_place = R.tolerance(
        obj_to_target,
        bounds=(0, TARGET_RADIUS),
        margin=jnp.linalg.norm(c["obj_init_pos"] - target),
        sigmoid="long_tail",
    )
    reward = 2 * grasped + 6 * R.hamacher_product(grasped, in_place)
    reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
    return reward, dict(
        success=obj_to_target <= 0.05,
        near_object=tcp_to_obj <= 0.03,
        grasp_success=v.touching("objGeom") & (tcp_opened > 0),
        grasp_reward=grasped,
        in_place_reward=in_place,
        obj_to_target=obj_to_target,
        unscaled_reward=reward,
    )


def _floor_ok(tcp_z, floor, margin):
    """above_floor: 1 over the floor, else a tolerance on how far below it the tool is."""
    below = R.tolerance(jnp.maximum(floor - tcp_z, 0.0), bounds=(0.0, 0.01), margin=margin, sigmoid="long_tail")
    return jnp.where(tcp_z >= floor, 1.0, below)


def _log_floor(radius, scale, offset):
    """scale * log(radius - 0.03) + offset outside a 3 cm radius, 0 inside it."""
    safe = jnp.where(radius > 0.03, radius - 0.03, 1.0)
    return jnp.where(radius > 0.03, scale * jnp.log(safe) + offset, 0.0)


class _OneObject(Task):
    hand_init_pos = (0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    touch_geoms = ("objGeom",)

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while object and goal are closer than 15 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.15

    def _grasp_success(self, v, c, obj, tcp_opened):
        return v.touching("objGeom") & (tcp_opened > 0) & (obj[2] - 0.02 > c["obj_init_pos"][2])


@register
class PushBack(_OneObject):
    name = "push-back-v3"
    xml = "sawyer_xyz/sawyer_push_back_v3.xml"
    hand_init_pos = HAND_INIT_F32
    reset_low = (-0.1, 0.8, 0.02, -0.1, 0.6, 0.0199)
    reset_high = (0.1, 0.85, 0.02, 0.1, 0.7, 0.0201)
    goal_low = (-0.1, 0.6, 0.0199)
    goal_high = (0.1, 0.7, 0.0201)
    OBJ_RADIUS = 0.007

    def objects(self, v):
        return v.geom_pos("objGeom"), self.geom_quat(v, "objGeom")

    def reset(self, sim, rv):
        # adjust_initObjPos keeps the geom's resting height
        return place_puck(sim, self.hand_init_pos, rv, resting_z=lambda v: v.geom_pos("objGeom")[2])

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        target_to_obj = jnp.linalg.norm(obj - target)
        target_to_obj_init = jnp.linalg.norm(obj_init - target)
        in_place = R.tolerance(target_to_obj, bounds=(0, TARGET_RADIUS), margin=target_to_obj_init, sigmoid="long_tail")
        grasped = _pad_caging(v, c, obj, self.OBJ_RADIUS, self.OBJ_RADIUS + 0.003, 0.01)
        reward = R.hamacher_product(grasped, in_place)
        pushing = (
            (tcp_to_obj < 0.01) & (0 < tcp_opened) & (tcp_opened < 0.55) & (target_to_obj_init - target_to_obj > 0.01)
        )
        reward = jnp.where(pushing, reward + 1.0 + 5.0 * in_place, reward)
        reward = jnp.where(target_to_obj < TARGET_RADIUS, 10.0, reward)
        return reward, dict(
            success=target_to_obj <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=self._grasp_success(v, c, obj, tcp_opened),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, puck, goal = obs[:3], obs[4:7], obs[-3:]
        to = first(
            [_far_xy(hand, puck, 0.04), jnp.abs(hand[2] - puck[2]) > 0.055],
            [puck + jnp.array([0.0, 0.0, 0.3]), puck],
            goal + jnp.stack([0.0, 0.0, hand[2]]),
        )
        grab = jnp.where(_far_xy(hand, puck, 0.04) | (jnp.abs(hand[2] - puck[2]) > 0.05), 0.0, 0.9)
        return action(move(hand, to, p=10.0), grab)


@register
class PickOutOfHole(_OneObject):
    name = "pick-out-of-hole-v3"
    xml = "sawyer_xyz/sawyer_pick_out_of_hole.xml"
    hand_low = (-0.5, 0.40, -0.05)
    reset_low = (0, 0.75, 0.02, -0.1, 0.5, 0.15)
    reset_high = (0, 0.75, 0.02, 0.1, 0.6, 0.3)
    goal_low = (-0.1, 0.5, 0.15)
    goal_high = (0.1, 0.6, 0.3)
    touch_geoms = ()

    def objects(self, v):
        return v.body_pos("obj"), v.body_quat("obj")

    def reset(self, sim, rv):
        return place_puck(sim, self.hand_init_pos, rv)

    def evaluate(self, v, c, obs, act):
        obj = obs[4:7]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        tcp = v.tcp_center
        obj_to_target = jnp.linalg.norm(obj - target)
        tcp_to_obj = jnp.linalg.norm(obj - tcp)
        # the hand must clear the hole's rim on the way out: a floor rising with the distance
        floor = _log_floor(jnp.linalg.norm(tcp[:2] - obj_init[:2]), 0.015, 0.15)
        above_floor = _floor_ok(tcp[2], floor, 0.02)
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            object_reach_radius=0.01,
            obj_radius=0.015,
            pad_success_thresh=0.02,
            xz_thresh=0.03,
            desired_gripper_effort=0.1,
            high_density=True,
        )
        in_place = R.tolerance(
            obj_to_target, bounds=(0, 0.02), margin=jnp.linalg.norm(obj_init - target), sigmoid="long_tail"
        )
        reward = R.hamacher_product(grasped, in_place)
        grasp_success = (tcp_to_obj < 0.04) & (obj[2] - 0.02 > obj_init[2]) & ~(obs[3] < 0.33)
        reward = jnp.where(grasp_success, reward + 1.0 + 5.0 * R.hamacher_product(in_place, above_floor), reward)
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)  # self.TARGET_RADIUS: 0.05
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
        hand, goal = obs[:3], obs[-3:]
        puck = obs[4:7] + jnp.array([0.0, 0.0, 0.02])
        to = first(
            [_far_xy(hand, puck, 0.02), jnp.abs(hand[2] - puck[2]) > 0.01, jnp.abs(hand[2] - goal[2]) > 0.04],
            [puck + jnp.array([0.0, 0.0, 0.15]), puck, jnp.stack([hand[0], hand[1], goal[2]])],
            goal,
        )
        grab = jnp.where(_far_xy(hand, puck, 0.02) | (jnp.abs(hand[2] - puck[2]) > 0.15), 0.0, 0.1)
        return action(move(hand, to, p=25.0), grab)


@register
class ShelfPlace(_OneObject):
    name = "shelf-place-v3"
    xml = "sawyer_xyz/sawyer_shelf_placing.xml"
    hand_init_pos = HAND_INIT_F32
    reset_low = (-0.1, 0.5, 0.019, -0.1, 0.8, 0.299)
    reset_high = (0.1, 0.6, 0.021, 0.1, 0.9, 0.301)
    goal_low = (-0.1, 0.8, 0.299)
    goal_high = (0.1, 0.9, 0.301)

    def valid_rand_vec(self, rv, xp=jnp):
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.1

    def objects(self, v):
        return v.body_pos("obj"), self.geom_quat(v, "objGeom")

    def reset(self, sim, rv):
        xp = sim.xp
        shelf = rv[3:] - xp.array([0.0, 0.0, 0.3])
        sim = sim.set_body_pos("shelf", shelf)  # in place from the first reset_model call
        sim = sim.reset_hand(self.hand_init_pos)
        v = sim.view()
        init_tcp = v.tcp_center
        obj = xp.concatenate([rv[:2], v.body_pos("obj")[2:3]])  # adjust_initObjPos: body z
        sim = sim.set_body_pos("shelf", shelf)
        sim = sim.forward()
        target = sim.site_pos_model("goal") + sim.body_pos_model("shelf")
        sim = set_obj_xyz(sim, obj)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        obj_to_target = jnp.linalg.norm(obj - target)
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        in_place = R.tolerance(
            obj_to_target, bounds=(0, TARGET_RADIUS), margin=jnp.linalg.norm(obj_init - target), sigmoid="long_tail"
        )
        grasped = R.gripper_caging_reward(
            v, c, act, obj, obj_radius=0.02, pad_success_thresh=0.05, object_reach_radius=0.01, xz_thresh=0.01
        )
        reward = R.hamacher_product(grasped, in_place)  # before in_place is cut below
        # under the shelf (in front of it, or past its front edge) in_place is cut
        low_in_x = (0.0 < obj[2]) & (obj[2] < 0.24) & (target[0] - 0.15 < obj[0]) & (obj[0] < target[0] + 0.15)
        y_lo = target[1] - 3 * TARGET_RADIUS
        in_front = low_in_x & (y_lo < obj[1]) & (obj[1] < target[1])
        bound_loss = R.hamacher_product((obj[1] - y_lo) / (3 * TARGET_RADIUS), (0.24 - obj[2]) / 0.24)
        in_place = jnp.where(in_front, jnp.clip(in_place - bound_loss, 0.0, 1.0), in_place)
        in_place = jnp.where(low_in_x & (obj[1] > target[1]), 0.0, in_place)
        lifted = (tcp_to_obj < 0.025) & (tcp_opened > 0) & (obj[2] - 0.01 > obj_init[2])
        reward = jnp.where(lifted, reward + 1.0 + 5.0 * in_place, reward)
        reward = jnp.where(obj_to_target < TARGET_RADIUS, 10.0, reward)
        return reward, dict(
            success=obj_to_target <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=self._grasp_success(v, c, obj, tcp_opened),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, shelf_x = obs[:3], obs[-3]
        raw = obs[4:7]
        block = raw + jnp.array([-0.005, 0.0, 0.015])
        to = first(
            [
                _far_xy(hand, block, 0.04),
                jnp.abs(hand[2] - block[2]) > 0.04,
                jnp.abs(hand[0] - shelf_x) > 0.02,
                hand[2] < 0.30,
            ],
            [
                block + jnp.array([0.0, 0.0, 0.3]),
                block,
                jnp.stack([shelf_x, hand[1], 0.3]),
                hand + jnp.array([0.0, 0.0, 0.30]),
            ],
            hand + jnp.array([0.0, 0.05, 0.0]),
        )
        grab = jnp.where(_far_xy(hand, raw, 0.04) | (jnp.abs(hand[2] - raw[2]) > 0.15), -1.0, 0.7)
        return action(move(hand, to, p=25.0), grab)


@register
class BinPicking(_OneObject):
    name = "bin-picking-v3"
    xml = "sawyer_xyz/sawyer_bin_picking.xml"
    hand_low = (-0.5, 0.40, 0.07)
    reset_low = (-0.21, 0.65, 0.02, 0.1199, 0.699, -0.001)
    reset_high = (-0.03, 0.75, 0.02, 0.1201, 0.701, 0.001)
    goal_low = (0.1199, 0.699, -0.001)
    goal_high = (0.1201, 0.701, 0.001)
    touch_geoms = ()

    def valid_rand_vec(self, rv, xp=jnp):
        return xp.asarray(True)

    def objects(self, v):
        return v.body_pos("obj"), v.body_quat("obj")

    def reset(self, sim, rv):
        xp = sim.xp
        sim = sim.reset_hand(self.hand_init_pos)
        v = sim.view()
        init_tcp = v.tcp_center
        obj = xp.concatenate([rv[:2], v.body_pos("obj")[2:3]])
        sim = set_obj_xyz(sim, obj)
        target = sim.view().body_pos("bin_goal")  # a static body: its live view never moves
        # upstream fixes the in-place margin at the first step (`_target_to_obj_init is None`)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp, target_to_obj_init=xp.zeros(()))

    def step_consts(self, v, c, obs, first_step):
        d = jnp.linalg.norm(obs[4:7] - c["target_pos"])
        return {**c, "target_to_obj_init": jnp.where(first_step, d, c["target_to_obj_init"])}

    def evaluate(self, v, c, obs, act):
        hand, obj = obs[:3], obs[4:7]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        target_to_obj = jnp.linalg.norm(obj - target)
        in_place = R.tolerance(
            target_to_obj, bounds=(0, TARGET_RADIUS), margin=c["target_to_obj_init"], sigmoid="long_tail"
        )
        # floors rising around the start and the bin: lift before carrying
        floor = jnp.minimum(
            _log_floor(jnp.linalg.norm(hand[:2] - obj_init[:2]), 0.02, 0.2),
            _log_floor(jnp.linalg.norm(hand[:2] - target[:2]), 0.02, 0.2),
        )
        above_floor = _floor_ok(hand[2], floor, 0.05)
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            obj_radius=0.015,
            pad_success_thresh=0.05,
            object_reach_radius=0.01,
            xz_thresh=0.01,
            desired_gripper_effort=0.7,
            high_density=True,
        )
        reward = R.hamacher_product(grasped, in_place)
        near_object = jnp.linalg.norm(obj - hand) < 0.04
        grasp_success = near_object & (obj[2] - 0.02 > obj_init[2]) & ~(obs[3] < 0.43)
        reward = jnp.where(grasp_success, reward + 1.0 + 5.0 * R.hamacher_product(above_floor, in_place), reward)
        reward = jnp.where(target_to_obj < TARGET_RADIUS, 10.0, reward)
        return reward, dict(
            success=target_to_obj <= 0.05,
            near_object=near_object,
            grasp_success=grasp_success,
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, raw = obs[:3], obs[4:7]
        cube = raw + jnp.array([0.0, 0.0, 0.03])
        cube = cube.at[1].set(jnp.maximum(0.675, jnp.minimum(cube[1], 0.725)))
        bin_ = jnp.array([0.12, 0.7, 0.02])
        to_bin = jnp.where(hand[2] < 0.15, hand + jnp.array([0.0, 0.0, 0.1]), jnp.array([0.12, 0.7, 0.18]))
        to = first(
            [_far_xy(hand, cube, 0.02), jnp.abs(hand[2] - cube[2]) > 0.01, _far_xy(hand, bin_, 0.02)],
            [cube + jnp.array([0.0, 0.0, 0.15]), cube, to_bin],
            bin_,
        )
        grab = jnp.where(_far_xy(hand, cube, 0.02) | (jnp.abs(hand[2] - cube[2]) > 0.02), -1.0, 0.6)
        return action(move(hand, to, p=25.0), grab)


@register
class HandInsert(_OneObject):
    name = "hand-insert-v3"
    xml = "sawyer_xyz/sawyer_table_with_hole.xml"
    hand_init_pos = HAND_INIT_F32
    hand_low = (-0.5, 0.40, -0.15)
    reset_low = (-0.1, 0.6, 0.05, -0.04, 0.8, -0.0201)
    reset_high = (0.1, 0.7, 0.05, 0.04, 0.88, -0.0199)
    goal_low = (-0.04, 0.8, -0.0201)
    goal_high = (0.04, 0.88, -0.0199)

    def objects(self, v):
        return v.body_pos("obj"), v.body_quat("obj")

    def reset(self, sim, rv):
        xp = sim.xp
        # z: init_config's 0.05 (the object z of the variation is not used)
        return place_object(sim, self.hand_init_pos, lambda v: (xp.concatenate([rv[:2], xp.array([0.05])]), rv[3:]))

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target, obj_init = c["target_pos"], c["obj_init_pos"]
        target_to_obj = jnp.linalg.norm(obj - target)
        in_place = R.tolerance(
            target_to_obj, bounds=(0, TARGET_RADIUS), margin=jnp.linalg.norm(obj_init - target), sigmoid="long_tail"
        )
        grasped = R.gripper_caging_reward(
            v,
            c,
            act,
            obj,
            object_reach_radius=0.01,
            obj_radius=0.015,
            pad_success_thresh=0.05,
            xz_thresh=0.005,
            high_density=True,
        )
        reward = R.hamacher_product(grasped, in_place)
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        reward = jnp.where((tcp_to_obj < 0.02) & (tcp_opened > 0), reward + 1.0 + 7.0 * in_place, reward)
        reward = jnp.where(target_to_obj < TARGET_RADIUS, 10.0, reward)
        return reward, dict(
            success=target_to_obj <= 0.05,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=self._grasp_success(v, c, obj, tcp_opened),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, obj, goal = obs[:3], obs[4:7], obs[-3:]
        to = first(
            [_far_xy(hand, obj, 0.02), jnp.abs(hand[2] - obj[2]) > 0.05, _far_xy(hand, goal, 0.04)],
            [
                obj + jnp.array([0.0, 0.0, 0.1]),
                obj + jnp.array([0.0, 0.0, 0.03]),
                jnp.stack([goal[0], goal[1], hand[2]]),
            ],
            goal,
        )
        grab = jnp.where(_far_xy(hand, obj, 0.02) | (jnp.abs(hand[2] - obj[2]) > 0.1), 0.0, 0.65)
        return action(move(hand, to, p=10.0), grab)


@register
class Sweep(_OneObject):
    name = "sweep-v3"
    xml = "sawyer_xyz/sawyer_sweep_v3.xml"
    reset_low = (-0.1, 0.6, 0.02)
    reset_high = (0.1, 0.7, 0.02)
    goal_low = (0.49, 0.6, 0.00)
    goal_high = (0.51, 0.7, 0.02)
    OBJ_RADIUS = 0.02

    def valid_rand_vec(self, rv, xp=jnp):
        return xp.asarray(True)

    def objects(self, v):
        return v.body_pos("obj"), v.body_quat("obj")

    def reset(self, sim, rv):
        xp = sim.xp
        obj = xp.concatenate([rv[:2], xp.array([0.02])])
        target = xp.stack([xp.asarray(0.5), rv[1], xp.asarray(0.01)])  # off the table edge, level with the puck
        return place_object(sim, self.hand_init_pos, lambda v: (obj, target))

    def evaluate(self, v, c, obs, act):
        obj = obs[4:7]
        grasped = _pad_caging(v, c, obj, self.OBJ_RADIUS, self.OBJ_RADIUS + 0.01, 0.005)
        return _sweep_reward(v, c, obs, c["target_pos"], grasped)

    def expert(self, obs):
        hand, raw, goal = obs[:3], obs[4:7], obs[-3:]
        cube = raw + jnp.array([0.0, 0.0, 0.015])
        left = hand[0] < 0.2  # the grab-and-descend steps only apply left of x = 0.2
        to = first(
            [left & _far_xy(hand, cube, 0.04), left & (jnp.abs(hand[2] - cube[2]) > 0.04)],
            [cube + jnp.array([0.0, 0.0, 0.3]), cube],
            goal + jnp.array([0.0, 0.0, 0.1]),
        )
        grab = first([_far_xy(hand, raw, 0.04) | (jnp.abs(hand[2] - raw[2]) > 0.15), raw[0] < 0.4], [-1.0, 0.7], -1.0)
        return action(move(hand, to, p=25.0), grab)


@register
class SweepInto(_OneObject):
    name = "sweep-into-v3"
    xml = "sawyer_xyz/sawyer_table_with_hole.xml"
    reset_low = (-0.1, 0.6, 0.02, -0.001, 0.8399, 0.0199)
    reset_high = (0.1, 0.7, 0.02, 0.001, 0.8401, 0.0201)
    goal_low = (-0.001, 0.8399, 0.0199)
    goal_high = (0.001, 0.8401, 0.0201)
    OBJ_RADIUS = 0.02
    GOAL = (0.0, 0.84, 0.02)  # the variation's goal part is unused: the hole is fixed

    def valid_rand_vec(self, rv, xp=jnp):
        return xp.linalg.norm(rv[:2] - xp.asarray(self.GOAL[:2])) >= 0.15

    def objects(self, v):
        return v.body_pos("obj"), self.geom_quat(v, "objGeom")

    def reset(self, sim, rv):
        xp = sim.xp
        return place_object(
            sim, self.hand_init_pos, lambda v: (xp.concatenate([rv[:2], v.body_pos("obj")[2:3]]), xp.asarray(self.GOAL))
        )

    def evaluate(self, v, c, obs, act):
        obj = obs[4:7]
        target = jnp.stack([c["target_pos"][0], c["target_pos"][1], obj[2]])
        grasped = _pad_caging(v, c, obj, self.OBJ_RADIUS, self.OBJ_RADIUS + 0.005, 0.01)
        return _sweep_reward(v, c, obs, target, grasped)

    def expert(self, obs):
        hand, raw, goal = obs[:3], obs[4:7], obs[-3:]
        cube = raw + jnp.array([-0.005, 0.0, 0.01])
        to = first(
            [_far_xy(hand, cube, 0.04), jnp.abs(hand[2] - cube[2]) > 0.04],
            [cube + jnp.array([0.0, 0.0, 0.3]), cube],
            goal,
        )
        grab = jnp.where(_far_xy(hand, raw, 0.04) | (jnp.abs(hand[2] - raw[2]) > 0.15), -1.0, 0.7)
        return action(move(hand, to, p=25.0), grab)


@register
class Soccer(_OneObject):
    name = "soccer-v3"
    xml = "sawyer_xyz/sawyer_soccer.xml"
    reset_low = (-0.1, 0.6, 0.03, -0.1, 0.8, 0.0)
    reset_high = (0.1, 0.7, 0.03, 0.1, 0.9, 0.0)
    goal_low = (-0.1, 0.8, 0.0)
    goal_high = (0.1, 0.9, 0.0)
    OBJ_RADIUS = 0.013
    TARGET_RADIUS = 0.07

    def objects(self, v):
        return v.body_pos("soccer_ball"), R.quat_from_xmat(v.body_xmat("soccer_ball"))

    def reset(self, sim, rv):
        xp = sim.xp
        target = rv[3:]
        sim = sim.set_body_pos("goal_whole", target)  # in place from the first reset_model call
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        obj = xp.concatenate([rv[:2], xp.array([0.03])])  # init_config's ball height
        sim = sim.set_body_pos("goal_whole", target)
        sim = set_obj_xyz(sim, obj)
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=obj, init_tcp=init_tcp)

    def evaluate(self, v, c, obs, act):
        obj, tcp_opened = obs[4:7], obs[3]
        target = c["target_pos"]
        scale = jnp.array([3.0, 1.0, 1.0])
        tcp_to_obj = jnp.linalg.norm(obj - v.tcp_center)
        target_to_obj = jnp.linalg.norm((obj - target) * scale)
        # upstream's margin is the ball's distance from its start (not the goal's)
        margin = jnp.linalg.norm((obj - c["obj_init_pos"]) * scale)
        in_place = R.tolerance(target_to_obj, bounds=(0, self.TARGET_RADIUS), margin=margin, sigmoid="long_tail")
        goal_line = target[1] - 0.1
        wide = (obj[1] > goal_line) & (jnp.abs(obj[0] - target[0]) > 0.10)
        in_place = jnp.where(
            wide, jnp.clip(in_place - 2 * ((obj[1] - goal_line) / (1 - goal_line)), 0.0, 1.0), in_place
        )
        grasped = _pad_caging(v, c, obj, self.OBJ_RADIUS, self.OBJ_RADIUS + 0.01, 0.005)
        reward = 3 * grasped + 6.5 * in_place
        reward = jnp.where(target_to_obj < self.TARGET_RADIUS, 10.0, reward)
        obj_to_target = jnp.linalg.norm(obj - target)
        return reward, dict(
            success=obj_to_target <= 0.07,
            near_object=tcp_to_obj <= 0.03,
            grasp_success=self._grasp_success(v, c, obj, tcp_opened),
            grasp_reward=grasped,
            in_place_reward=in_place,
            obj_to_target=obj_to_target,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand, goal = obs[:3], obs[-3:]
        ball = obs[4:7] + jnp.array([0.0, 0.0, 0.03])
        desired_z = jnp.where(jnp.linalg.norm(hand[:2] - ball[:2]) < 0.02, 0.1, 0.03)
        offset = 0.03
        push = first(
            [ball[0] - goal[0] < -0.05, ball[0] - goal[0] > 0.05],
            [ball + jnp.array([-offset, 0.0, 0.0]), ball + jnp.array([offset, 0.0, 0.0])],
            ball + jnp.array([0.0, -offset, 0.0]),
        )
        push = push.at[2].set(desired_z)
        to = jnp.where(jnp.linalg.norm(hand - push) > 0.01, push, ball)
        return action(move(hand, to, p=25.0), 1.0)
