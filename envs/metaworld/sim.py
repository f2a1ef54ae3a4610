"""The physics a Meta-World task reads and writes, the same on both backends.

A task's code never touches MuJoCo directly. It reads a `View` (named access to a `Phys`
snapshot: positions, orientations, contact forces) and edits the episode through a `Sim`:

    sim = sim.reset_hand(hand_init_pos)          # 50 env steps of mocap to the start pose
    sim = sim.set_body_pos("box", rand_vec)      # a per-episode model edit
    sim = sim.set_state(qpos, qvel)              # then mj_forward, like gymnasium's set_state
    v = sim.view()                               # what the data holds now

`NativeSim` runs the MuJoCo C library on one MjModel/MjData pair (each op mutates and
returns the same object); `MjxSim` (envs/metaworld/mjx_backend.py) is the functional MJX
twin (each op returns a new value). Both keep MuJoCo's own semantics: after `mj_step` the
data's positions are those computed at the start of the last substep, and only
`set_state`/`forward` recompute them, so code that reads the view between ops sees exactly
what Meta-World's code sees at the same point.

Model edits that vary per episode are limited to `body_pos` and `site_pos` (the only model
fields Meta-World's resets write), so the MJX backend carries just those two arrays per env.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# Meta-World's mocap weld (SawyerMocapBase.reset_mocap_welds) and hand orientation.
WELD_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])
MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0])
FRAME_SKIP = 5
HAND_RESET_STEPS = 50


@dataclasses.dataclass(frozen=True)
class Index:
    """Name -> id tables of one task model (static Python data, closed over by jitted code)."""

    body: dict[str, int]
    site: dict[str, int]
    geom: dict[str, int]
    joint_qpos: dict[str, int]
    joint_dof: dict[str, int]
    nq: int
    nv: int
    touch_geoms: tuple[str, ...]  # geoms whose contact with the finger pads a task checks

    @classmethod
    def from_model(cls, model: mujoco.MjModel, touch_geoms: tuple[str, ...] = ()) -> Index:
        def names(kind, n):
            out = {}
            for i in range(n):
                name = mujoco.mj_id2name(model, kind, i)
                if name:
                    out[name] = i
            return out

        joints = names(mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
        idx = cls(
            body=names(mujoco.mjtObj.mjOBJ_BODY, model.nbody),
            site=names(mujoco.mjtObj.mjOBJ_SITE, model.nsite),
            geom=names(mujoco.mjtObj.mjOBJ_GEOM, model.ngeom),
            joint_qpos={n: int(model.jnt_qposadr[i]) for n, i in joints.items()},
            joint_dof={n: int(model.jnt_dofadr[i]) for n, i in joints.items()},
            nq=model.nq,
            nv=model.nv,
            touch_geoms=tuple(touch_geoms),
        )
        for g in ("leftpad_geom", "rightpad_geom", *touch_geoms):
            if g not in idx.geom:
                raise ValueError(f"model has no geom {g!r}")
        return idx

    def __hash__(self):  # identity: one Index per loaded model
        return id(self)

    def __eq__(self, other):
        return self is other


@struct.dataclass
class Phys:
    """A snapshot of the simulation state a task reads (one env; vmap adds a batch axis).

    touch: float [2, T], the summed normal contact force between the left / right finger pad
    geom and each of the task's `touch_geoms` (Meta-World's `touching_object`).
    """

    qpos: Any
    qvel: Any
    xpos: Any
    xquat: Any
    xmat: Any
    site_xpos: Any
    site_xmat: Any
    geom_xpos: Any
    geom_xmat: Any
    mocap_pos: Any
    touch: Any


class View:
    """Named, read-only access to a Phys snapshot.

    `xp` is the array namespace: jax.numpy in jitted obs/reward code and in the MJX sim,
    numpy (float64, like Meta-World itself) in the native sim's resets.
    """

    def __init__(self, phys: Phys, index: Index, xp=jnp):
        self.p, self.ix, self.xp = phys, index, xp

    def body_pos(self, name):
        return self.xp.asarray(self.p.xpos)[self.ix.body[name]]

    def body_quat(self, name):
        return self.xp.asarray(self.p.xquat)[self.ix.body[name]]

    def body_xmat(self, name):
        return self.xp.asarray(self.p.xmat)[self.ix.body[name]].reshape(3, 3)

    def site_pos(self, name):
        return self.xp.asarray(self.p.site_xpos)[self.ix.site[name]]

    def site_xmat(self, name):
        return self.xp.asarray(self.p.site_xmat)[self.ix.site[name]].reshape(3, 3)

    def geom_pos(self, name):
        return self.xp.asarray(self.p.geom_xpos)[self.ix.geom[name]]

    def geom_xmat(self, name):
        return self.xp.asarray(self.p.geom_xmat)[self.ix.geom[name]].reshape(3, 3)

    def joint_qpos(self, name):
        return self.xp.asarray(self.p.qpos)[self.ix.joint_qpos[name]]

    @property
    def qpos(self):
        return self.xp.asarray(self.p.qpos)

    @property
    def qvel(self):
        return self.xp.asarray(self.p.qvel)

    @property
    def hand_pos(self):
        return self.body_pos("hand")

    @property
    def tcp_center(self):
        """Midpoint of the two finger sites (SawyerMocapBase.tcp_center)."""
        return (self.site_pos("rightEndEffector") + self.site_pos("leftEndEffector")) / 2.0

    def touching(self, geom_name):
        """Both pads push on the geom (SawyerXYZEnv.touching_object)."""
        k = self.ix.touch_geoms.index(geom_name)
        t = self.xp.asarray(self.p.touch)
        return (t[0, k] > 0) & (t[1, k] > 0)


# ---------------------------------------------------------------------------------------
# Native backend: MuJoCo C on one MjModel/MjData pair.


def load_model(xml_path: str) -> mujoco.MjModel:
    """The task model as Meta-World builds it: XML as shipped, mocap welds reset."""
    model = mujoco.MjModel.from_xml_path(xml_path)
    for i in range(model.neq):
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_data[i, : WELD_DATA.size] = WELD_DATA
    return model


def touch_forces_native(model, data, index: Index) -> np.ndarray:
    """[2, T] summed efc_force of pad-geom contacts (as touching_object sums them)."""
    out = np.zeros((2, len(index.touch_geoms)))
    n = data.ncon
    if n == 0 or not index.touch_geoms:
        return out
    g1 = data.contact.geom1[:n]
    g2 = data.contact.geom2[:n]
    force = data.efc_force[data.contact.efc_address[:n]]
    for side, pad in enumerate(("leftpad_geom", "rightpad_geom")):
        pid = index.geom[pad]
        has_pad = (g1 == pid) | (g2 == pid)
        for k, g in enumerate(index.touch_geoms):
            gid = index.geom[g]
            sel = has_pad & ((g1 == gid) | (g2 == gid))
            out[side, k] = force[sel].sum()
    return out


def phys_native(model, data, index: Index) -> Phys:
    return Phys(
        qpos=data.qpos.copy(),
        qvel=data.qvel.copy(),
        xpos=data.xpos.copy(),
        xquat=data.xquat.copy(),
        xmat=data.xmat.copy(),
        site_xpos=data.site_xpos.copy(),
        site_xmat=data.site_xmat.copy(),
        geom_xpos=data.geom_xpos.copy(),
        geom_xmat=data.geom_xmat.copy(),
        mocap_pos=data.mocap_pos.copy(),
        touch=touch_forces_native(model, data, index),
    )


class NativeSim:
    """The `Sim` ops on MuJoCo C (mutating; each op returns self so task code reads the
    same as for the functional MJX sim)."""

    xp = np

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, index: Index):
        self.model, self.data, self.index = model, data, index

    def view(self) -> View:
        return View(phys_native(self.model, self.data, self.index), self.index, np)

    def set_body_pos(self, name, pos):
        self.model.body_pos[self.index.body[name]] = np.asarray(pos, np.float64)
        return self

    def set_site_pos(self, name, pos):
        self.model.site_pos[self.index.site[name]] = np.asarray(pos, np.float64)
        return self

    def body_pos_model(self, name):
        """The model's (not the data's) position of a body, as `model.body(name).pos`."""
        return self.model.body_pos[self.index.body[name]].copy()

    def site_pos_model(self, name):
        return self.model.site_pos[self.index.site[name]].copy()

    def set_state(self, qpos, qvel):
        self.data.qpos[:] = np.asarray(qpos, np.float64)
        self.data.qvel[:] = np.asarray(qvel, np.float64)
        mujoco.mj_forward(self.model, self.data)
        return self

    def forward(self):
        mujoco.mj_forward(self.model, self.data)
        return self

    def simulate(self, ctrl, n_frames=FRAME_SKIP):
        self.data.ctrl[:] = np.asarray(ctrl, np.float64)
        mujoco.mj_step(self.model, self.data, nstep=n_frames)
        return self

    def set_mocap(self, pos, quat=MOCAP_QUAT):
        self.data.mocap_pos[0] = np.asarray(pos, np.float64)
        self.data.mocap_quat[0] = np.asarray(quat, np.float64)
        return self

    def reset_hand(self, hand_init_pos, steps: int = HAND_RESET_STEPS):
        """SawyerXYZEnv._reset_hand: hold the mocap at the start pose, gripper open."""
        for _ in range(steps):
            self.set_mocap(hand_init_pos)
            self.simulate([-1.0, 1.0])
        return self

    @property
    def qpos(self):
        return self.data.qpos.copy()

    @property
    def qvel(self):
        return self.data.qvel.copy()

    def write_qpos(self, qpos):
        """data.qpos = qpos WITHOUT mj_forward (Meta-World's raw `data.joint(j).qpos = v`,
        e.g. the window resets): the data's positions stay those of the old qpos until the
        next step or forward."""
        self.data.qpos[:] = np.asarray(qpos, np.float64)
        return self
