"""box-close-v3: lift a lid by its handle and put it on a box (SawyerBoxCloseEnvV3 and its
scripted policy)."""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, set_obj_xyz
from .doors import _floor_funnel, f32

LID_Z = f32(0.02)[0]  # init_config["obj_init_pos"][-1], a float32 0.02


@register
class BoxClose(Task):
    name = "box-close-v3"
    xml = "sawyer_xyz/sawyer_box.xml"
    hand_init_pos = f32(0.0, 0.6, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    reset_low = (-0.05, 0.5, 0.02, -0.1, 0.7, 0.133)  # lid x-y-z, box (goal) x-y-z
    reset_high = (0.05, 0.55, 0.02, 0.1, 0.8, 0.133)
    goal_low = (-0.1, 0.7, 0.133)
    goal_high = (0.1, 0.8, 0.133)

    def valid_rand_vec(self, rv, xp=jnp):
        # reset_model redraws while the lid and the box are closer than 25 cm in x-y
        return xp.linalg.norm(rv[:2] - rv[3:5]) >= 0.25

    def objects(self, v):
        return v.body_pos("top_link"), v.body_quat("top_link")

    def reset(self, sim, rv):
        xp = sim.xp
        target = rv[3:]
        # upstream's reset() runs reset_model twice; the first run already moved the box
        # (its height is the static body's own, read back from the data)
        first_box = xp.concatenate([target[:2], sim.body_pos_model("boxbody")[2:]])
        sim = sim.set_body_pos("boxbody", first_box).set_site_pos("goal", target)
        sim = sim.reset_hand(self.hand_init_pos)
        box_height = sim.view().body_pos("boxbody")[2]
        lid = xp.concatenate([rv[:2], xp.array([LID_Z])])
        sim = sim.set_body_pos("boxbody", xp.concatenate([target[:2], box_height[None]]))
        sim = sim.simulate(xp.array([-1.0, 1.0]))  # frame_skip bare mj_steps (ctrl unchanged)
        sim = set_obj_xyz(sim, lid)
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=lid)

    def evaluate(self, v, c, obs, act):
        target = c["target_pos"]
        grab = jnp.clip((jnp.clip(act[3], -1, 1) + 1.0) / 2.0, 0.0, 1.0)
        # the lid upright is quat [.707, 0, 0, .707]; its distance approximates the angle
        quat_error = jnp.linalg.norm(obs[7:11] - jnp.array([0.707, 0, 0, 0.707]))
        reward_quat = jnp.maximum(1.0 - quat_error / 0.2, 0.0)
        hand = obs[:3]
        lid = obs[4:7] + jnp.array([0.0, 0.0, 0.02])
        above_floor = _floor_funnel(hand, lid, 0.02)
        in_place = R.tolerance(jnp.linalg.norm(hand - lid), bounds=(0, 0.02), margin=0.5, sigmoid="long_tail")
        ready = R.hamacher_product(above_floor, in_place)
        pos_error = (target - lid) * jnp.array([1.0, 1.0, 3.0])  # z error weighted up
        lifted = 0.2 * (lid[2] > 0.04) + 0.8 * R.tolerance(
            jnp.linalg.norm(pos_error), bounds=(0, 0.05), margin=0.25, sigmoid="long_tail"
        )
        reward = 2.0 * R.hamacher_product(grab, ready) + 8.0 * lifted
        success = jnp.linalg.norm(obs[4:7] - target) < 0.08
        reward = jnp.where(success, 10.0, reward) * reward_quat
        return reward, dict(
            success=success,
            near_object=ready,
            grasp_success=grab >= 0.5,
            grasp_reward=grab,
            in_place_reward=lifted,
            obj_to_target=0.0,
            unscaled_reward=reward,
        )

    def expert(self, obs):
        hand = obs[:3]
        lid = obs[4:7] + jnp.array([0.0, 0.0, 0.02])
        box = jnp.stack([obs[-3], obs[-2], jnp.asarray(0.15, obs.dtype)])
        far_xy = jnp.linalg.norm(hand[:2] - lid[:2]) > 0.01
        to = first(
            [
                far_xy,  # above the lid
                jnp.abs(hand[2] - lid[2]) > 0.05,  # down onto its handle
                jnp.abs(hand[2] - box[2]) > 0.04,
            ],  # up to the box's height
            [jnp.stack([lid[0], lid[1], jnp.asarray(0.2, obs.dtype)]), lid, jnp.stack([hand[0], hand[1], box[2]])],
            box,
        )  # over to the box
        grab = jnp.where(far_xy | (jnp.abs(hand[2] - lid[2]) > 0.13), 0.5, 1.0)
        return action(move(hand, to, p=25.0), grab)
