"""window-open-v3, window-close-v3: a sliding window pane with a handle (SawyerWindowOpenEnvV3,
SawyerWindowCloseEnvV3 and their scripted policies).

Two upstream quirks are kept for parity:
- reset() runs reset_model twice (SawyerXYZEnv.reset, then MujocoEnv.reset after
  mj_resetData), so the window body already sits at its variation's position while the
  second run resets the hand; the resets here move it there first.
- reset_model writes the slide joint as `data.joint("window_slide").qpos = ...` with no
  mj_forward: the reset observation and the handle's initial position are read from data
  computed before the write (for window-close the pane then jumps 0.2 on the first step).
"""

from __future__ import annotations

import jax.numpy as jnp

from .. import rewards as R
from ..task import Task, register
from .common import action, first, move, put
from .doors import f32

TARGET_RADIUS = 0.05
HANDLE_RADIUS = 0.02


class _Window(Task):
    xml = "sawyer_xyz/sawyer_window_horizontal.xml"
    hand_init_pos = f32(0.0, 0.4, 0.2)
    hand_low = (-0.5, 0.40, 0.05)
    hand_high = (0.5, 1.0, 0.5)
    goal_low = (-0.5, 0.40, 0.05)
    goal_high = (0.5, 1.0, 0.5)
    handle_site = ""
    reach_sigmoid = ""

    def objects(self, v):
        return v.site_pos(self.handle_site), jnp.zeros(4)

    def _reset(self, sim, rv, target, handle_offset, slide):
        xp = sim.xp
        sim = sim.set_body_pos("window", rv).set_site_pos("goal", target)  # first-run edits
        sim = sim.reset_hand(self.hand_init_pos)
        init_tcp = sim.view().tcp_center
        sim = sim.set_body_pos("window", rv)
        handle_init = sim.view().site_pos(self.handle_site) + xp.asarray(handle_offset)  # stale data
        slide_adr = self.index.joint_qpos["window_slide"]
        sim = sim.write_qpos(put(xp, sim.qpos, slide_adr, slide))  # no mj_forward, as upstream
        sim = sim.set_site_pos("goal", target)
        return sim, dict(target_pos=target, obj_init_pos=rv, init_tcp=init_tcp, handle_init=handle_init)

    def _evaluate(self, v, c, obj_init_x):
        obj, tcp, target = v.site_pos(self.handle_site), v.tcp_center, c["target_pos"]
        target_to_obj = jnp.abs(obj[0] - target[0])
        target_to_obj_init = jnp.abs(obj_init_x - target[0])
        in_place = R.tolerance(
            target_to_obj,
            bounds=(0, TARGET_RADIUS),
            margin=jnp.abs(target_to_obj_init - TARGET_RADIUS),
            sigmoid="long_tail",
        )
        tcp_to_obj = jnp.linalg.norm(obj - tcp)
        tcp_to_obj_init = jnp.linalg.norm(c["handle_init"] - c["init_tcp"])
        reach = R.tolerance(
            tcp_to_obj,
            bounds=(0, HANDLE_RADIUS),
            margin=jnp.abs(tcp_to_obj_init - HANDLE_RADIUS),
            sigmoid=self.reach_sigmoid,
        )
        reward = 10 * R.hamacher_product(reach, in_place)
        return reward, dict(
            success=target_to_obj <= TARGET_RADIUS,
            near_object=tcp_to_obj <= 0.05,
            grasp_success=1.0,
            grasp_reward=reach,
            in_place_reward=in_place,
            obj_to_target=target_to_obj,
            unscaled_reward=reward,
        )

    def _expert(self, obs, offset, above, push):
        hand = obs[:3]
        window = obs[4:7] + jnp.array(offset)
        to = first(
            [jnp.linalg.norm(hand[:2] - window[:2]) > 0.04, jnp.abs(hand[2] - window[2]) > 0.02],
            [window + jnp.array([0.0, 0.0, above]), window],
            window + jnp.array([push, 0.0, 0.0]),
        )
        return action(move(hand, to, p=25.0), 1.0)


@register
class WindowOpen(_Window):
    name = "window-open-v3"
    reset_low = (-0.1, 0.7, 0.16)
    reset_high = (0.1, 0.9, 0.16)
    handle_site = "handleOpenStart"
    reach_sigmoid = "long_tail"

    def reset(self, sim, rv):
        return self._reset(sim, rv, rv + sim.xp.array([0.2, 0.0, 0.0]), (0.0, 0.0, 0.0), 0.0)

    def evaluate(self, v, c, obs, act):
        return self._evaluate(v, c, c["obj_init_pos"][0])

    def expert(self, obs):
        return self._expert(obs, (-0.03, -0.03, -0.08), 0.3, 0.1)


@register
class WindowClose(_Window):
    name = "window-close-v3"
    reset_low = (0.0, 0.75, 0.2)
    reset_high = (0.0, 0.9, 0.2)
    handle_site = "handleCloseStart"
    reach_sigmoid = "gaussian"

    def reset(self, sim, rv):
        return self._reset(sim, rv, rv, (0.2, 0.0, 0.0), 0.2)

    def evaluate(self, v, c, obs, act):
        return self._evaluate(v, c, c["handle_init"][0])

    def expert(self, obs):
        return self._expert(obs, (0.03, -0.03, -0.08), 0.25, -0.1)
