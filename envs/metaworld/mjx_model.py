"""Meta-World's task models, adapted so that MJX (`impl='jax'`, mujoco-mjx 3.3.0) loads
them and steps them at a cost an accelerator can batch.

    model = adapt_for_mjx(task.xml_path, task)            # a mujoco.MjModel
    mx = mjx.put_model(model)

As shipped, `mjx.put_model` accepts 11 of the 50 models. The edits below are made on the
installed metaworld XML through `mujoco.MjSpec` (nothing vendored), each one small and
local; docs/metaworld_mjx.md says why each keeps the task:

1. Arm links do not collide: only the gripper (the `right_hand` subtree: hand mesh,
   claws, pads) and the scene do. The one colliding link mesh (right_l6, 324 hull
   vertices) touches nothing in the scripted episodes of any of the 50 tasks (and, with
   its contype/conaffinity, pairs with nothing as shipped: a guard, not a saving).
   Parts of one fixture that never come within 1 cm over their joint ranges are excluded
   (`prune_distance`; conservative: 5 pairs in door-lock/unlock).
2. The hand mesh's convex hull is rebuilt with at most `hand_hull_vertices` vertices
   (MuJoCo's own `maxhullvert`): 883 hull vertices as shipped, the one mesh that made XLA
   ask for 71 GB at batch 4096. Rendering still uses the full mesh.
3. A colliding cylinder that meets a box or a mesh (pairs MJX 3.3.0 cannot collide) is
   replaced in place (same geom id, name, frame and body inertia) by a convex N-sided
   prism mesh with the cylinder's cross-section area and length.
4. MJX refuses margin/gap on mesh pairs: a geom with a margin that meets a mesh gets
   margin 0, and a box/sphere/capsule is inflated by the margin it loses (the finger pads'
   1 mm), so its contacts start and settle where they did.
5. The mocap weld's eq_data is set as Meta-World sets it (sim.load_model).
6. Solver levers (`iterations`, `ls_iterations`, `solver`, `cone`; shipped: Newton 50/50, elliptic) and
   MJX's contact caps (`max_geom_pairs`, `max_contact_points` numerics) are options,
   all off / as shipped by default. MJX computes in float32 by default (jax x64 off).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Iterable

import mujoco
import numpy as np

from .sim import WELD_DATA

_T = mujoco.mjtGeom
ROBOT_ROOT = "base"  # the Sawyer's root body in every Meta-World model
GRIPPER_ROOT = "right_hand"  # hand mesh, claws and finger pads below it


@dataclasses.dataclass(frozen=True)
class MjxOptions:
    """How a model is adapted. Defaults: every change MJX needs, nothing more, solver as
    shipped."""

    prism_sides: int = 16  # cylinder -> N-sided prism
    hand_hull_vertices: int | None = 64  # maxhullvert of the gripper meshes (None: as shipped)
    arm_collisions: bool = False  # True keeps the arm links' collisions (costly)
    inflate_margins: bool = True  # False: just zero the refused margins
    iterations: int | None = None  # solver iterations (None: the model's, 50)
    ls_iterations: int | None = None  # line-search iterations (None: the model's, 50)
    solver: str | None = None  # "newton" | "cg" (None: the model's, Newton)
    cone: str | None = None  # "elliptic" | "pyramidal" friction cones (None: the model's, elliptic)
    max_geom_pairs: int | None = None  # MJX broad-phase cap per collision group
    max_contact_points: int | None = None  # MJX cap on contacts per condim group
    prune_distance: float | None = 0.01  # exclude body pairs that never come this close (None: off)
    prune_samples: int = 256  # joint configurations swept for that


@dataclasses.dataclass
class AdaptReport:
    """What adapt_for_mjx changed (for docs, tests and the benchmark)."""

    disabled: list = dataclasses.field(default_factory=list)  # geom names: arm links
    prisms: list = dataclasses.field(default_factory=list)  # cylinders -> prisms
    margins: list = dataclasses.field(default_factory=list)  # (geom, margin removed, inflated)
    hulls: list = dataclasses.field(default_factory=list)  # (mesh, hull verts before, after)
    excluded: list = dataclasses.field(default_factory=list)  # body pairs that never touch
    pairs_before: int = 0
    pairs_after: int = 0
    contacts_before: int | None = None  # MJX contact slots; None: MJX cannot load the model
    contacts_after: int = 0


def _subtree(m: mujoco.MjModel, root: str) -> set[int]:
    r = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, root)
    if r < 0:
        raise ValueError(f"model has no body {root!r}")
    out = set()
    for b in range(m.nbody):
        x = b
        while x > 0:
            if x == r:
                out.add(b)
                break
            x = m.body_parentid[x]
    return out


def geom_name(m: mujoco.MjModel, g: int) -> str:
    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"


def contact_slots(m: mujoco.MjModel) -> int | None:
    """MJX's contact slots for a model (mjx.make_data(m).ncon), None if MJX cannot collide
    some pair of it."""
    from mujoco.mjx._src import collision_driver

    try:
        return int(collision_driver.make_condim(m).size)
    except KeyError:
        return None


def _pairs(m: mujoco.MjModel):
    from mujoco.mjx._src import collision_driver

    return list(collision_driver.geom_pairs(m))


def prism_vertices(radius: float, half_length: float, sides: int) -> np.ndarray:
    """An N-gon prism along z with the circle's area (so the same volume and mass): its
    circumradius is r*sqrt(2pi / (N sin(2pi/N))), its faces are r*cos(pi/N) of that."""
    rc = radius * math.sqrt(2 * math.pi / (sides * math.sin(2 * math.pi / sides)))
    a = (np.arange(sides) + 0.5) * 2 * math.pi / sides
    ring = np.stack([rc * np.cos(a), rc * np.sin(a)], 1)
    return np.concatenate([np.column_stack([ring, np.full(sides, z)]) for z in (-half_length, half_length)])


def _supported(t1, t2) -> bool:
    from mujoco.mjx._src import collision_driver

    t1, t2 = sorted((int(t1), int(t2)))
    return collision_driver.has_collision_fn(_T(t1), _T(t2))


def adapt_for_mjx(
    model_or_xml_path, task=None, options: MjxOptions = MjxOptions(), *, report: AdaptReport | None = None
) -> mujoco.MjModel:
    """The task model with the edits of the module docstring, as a mujoco.MjModel that both
    `mjx.put_model` and MuJoCo C accept.

    model_or_xml_path: a model XML path (a Task's `xml_path`), or a Task (its xml is used).
    An MjModel cannot be turned back into an editable spec in mujoco 3.3.0, so pass the path.
    task: optional; its touch geoms are checked to survive as colliding geoms.
    report: an AdaptReport to fill with what was changed.
    """
    if hasattr(model_or_xml_path, "xml_path"):
        task = task or model_or_xml_path
        model_or_xml_path = model_or_xml_path.xml_path
    if isinstance(model_or_xml_path, mujoco.MjModel):
        raise TypeError(
            "adapt_for_mjx needs the model's XML path (MjSpec cannot be rebuilt "
            "from a compiled MjModel in mujoco 3.3.0)"
        )
    rep = report if report is not None else AdaptReport()
    spec = mujoco.MjSpec.from_file(str(model_or_xml_path))
    m0 = spec.compile()
    if len(spec.geoms) != m0.ngeom:
        raise RuntimeError("spec geoms do not map 1:1 to compiled geoms")
    sgeom = list(spec.geoms)
    for g in range(m0.ngeom):  # spec order is compile order; check it
        if (
            sgeom[g].parent.name != (mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_BODY, m0.geom_bodyid[g]) or "")
            or sgeom[g].type != m0.geom_type[g]
        ):
            raise RuntimeError(f"spec geom {g} is not compiled geom {g}")

    rep.pairs_before = len(_pairs(m0))
    rep.contacts_before = contact_slots(m0)
    robot, gripper = _subtree(m0, ROBOT_ROOT), _subtree(m0, GRIPPER_ROOT)
    colliding = lambda mm, g: bool(mm.geom_contype[g] | mm.geom_conaffinity[g])  # noqa: E731

    # a scratch copy of the compiled model mirrors the spec edits, to recompute pairs
    scratch = copy.copy(m0)

    # 1. arm links out of collision
    if not options.arm_collisions:
        for g in range(m0.ngeom):
            if colliding(m0, g) and m0.geom_bodyid[g] in robot - gripper:
                sgeom[g].contype = sgeom[g].conaffinity = 0
                scratch.geom_contype[g] = scratch.geom_conaffinity[g] = 0
                rep.disabled.append(geom_name(m0, g))

    # 2. coarser hulls for the gripper's meshes
    if options.hand_hull_vertices is not None:
        meshes = {
            int(m0.geom_dataid[g])
            for g in range(m0.ngeom)
            if colliding(m0, g) and m0.geom_type[g] == _T.mjGEOM_MESH and m0.geom_bodyid[g] in gripper
        }
        smeshes = list(spec.meshes)
        for i in sorted(meshes):
            before = int(m0.mesh_graph[m0.mesh_graphadr[i]])
            if before > options.hand_hull_vertices:
                smeshes[i].maxhullvert = int(options.hand_hull_vertices)
                rep.hulls.append([mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_MESH, i), before, None])

    # 3. cylinders that meet a box or a mesh become prisms (to a fixpoint: a prism is a
    # mesh, and cylinder-mesh is unsupported too)
    types = scratch.geom_type.copy()
    pairs = _pairs(scratch)
    prism = set()
    changed = True
    while changed:
        changed = False
        for g1, g2, _ in pairs:
            if not _supported(types[g1], types[g2]):
                for g in (g1, g2):
                    if types[g] == _T.mjGEOM_CYLINDER:
                        types[g] = _T.mjGEOM_MESH
                        prism.add(g)
                        changed = True
                if not _supported(types[g1], types[g2]):
                    raise NotImplementedError(
                        f"no MJX collision for {geom_name(m0, g1)} / {geom_name(m0, g2)}: "
                        f"{_T(types[g1])}, {_T(types[g2])}"
                    )

    # 4. margins MJX refuses (mesh pairs): zero them, inflate primitives by what they lose
    loses = set()
    for g1, g2, _ in pairs:
        if _T.mjGEOM_MESH in (types[g1], types[g2]):
            for g in (g1, g2):
                if scratch.geom_margin[g] > 0 or scratch.geom_gap[g] > 0:
                    loses.add(g)
    inflate = {}
    for g in sorted(loses):
        extra = float(m0.geom_margin[g] - m0.geom_gap[g]) if options.inflate_margins else 0.0
        inflate[g] = extra
        rep.margins.append((geom_name(m0, g), float(m0.geom_margin[g]), extra))
        sgeom[g].margin = 0.0
        sgeom[g].gap = 0.0

    for g in sorted(prism):
        r, h = m0.geom_size[g][:2]
        extra = inflate.get(g, 0.0)
        verts = prism_vertices(r + extra, h + extra, options.prism_sides)
        mesh = spec.add_mesh()
        mesh.name = f"mjx_prism_{g}"
        mesh.uservert = verts.ravel().tolist()
        sg = sgeom[g]
        sg.type = _T.mjGEOM_MESH
        sg.meshname = mesh.name
        sg.fromto = [np.nan, 0, 0, 0, 0, 0]
        sg.pos, sg.quat = m0.geom_pos[g].copy(), m0.geom_quat[g].copy()  # compiled frame (fromto resolved)
        rep.prisms.append(geom_name(m0, g))
    for g, extra in inflate.items():
        if g in prism or extra == 0.0:
            continue
        t, size = m0.geom_type[g], m0.geom_size[g].copy()
        if t == _T.mjGEOM_BOX:
            size += extra
        elif t in (_T.mjGEOM_SPHERE, _T.mjGEOM_CAPSULE, _T.mjGEOM_CYLINDER):
            size[0] += extra
        else:  # meshes (and anything else) just lose the margin
            continue
        sg = sgeom[g]
        sg.fromto = [np.nan, 0, 0, 0, 0, 0]
        sg.pos, sg.quat, sg.size = m0.geom_pos[g].copy(), m0.geom_quat[g].copy(), size

    # 1b. body pairs that can never touch (fixtures' parts apart over their joint ranges,
    # scene parts out of the gripper's reach)
    if options.prune_distance is not None:
        for b1, b2 in _unreachable_body_pairs(scratch, robot, gripper, options.prune_distance, options.prune_samples):
            ex = spec.add_exclude()
            ex.bodyname1, ex.bodyname2 = _body_name(sgeom, m0, b1), _body_name(sgeom, m0, b2)
            rep.excluded.append((ex.bodyname1, ex.bodyname2))

    # 6. solver and contact-cap levers
    if options.iterations is not None:
        spec.option.iterations = int(options.iterations)
    if options.ls_iterations is not None:
        spec.option.ls_iterations = int(options.ls_iterations)
    if options.solver is not None:
        spec.option.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[
            options.solver.lower()
        ]
    if options.cone is not None:  # MJX's Newton builds a dense nefc x nefc matrix for elliptic cones
        cones = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}
        if options.cone.lower() not in cones:
            raise ValueError(f"cone must be one of {sorted(cones)}, got {options.cone!r}")
        spec.option.cone = cones[options.cone.lower()]
    for key in ("max_geom_pairs", "max_contact_points"):
        val = getattr(options, key)
        if val is not None:
            num = spec.add_numeric()
            num.name, num.data = key, [float(val)]

    m = spec.compile()
    if m.nbody != m0.nbody or m.ngeom != m0.ngeom:
        raise RuntimeError("adaptation changed the body or geom tables")
    # the body inertias and the prisms' frames as shipped (a prism's area matches the
    # cylinder's, its second moments differ by < 1%; keep the model's own dynamics)
    m.body_mass[:] = m0.body_mass
    m.body_inertia[:] = m0.body_inertia
    m.body_ipos[:] = m0.body_ipos
    m.body_iquat[:] = m0.body_iquat
    for g in prism:
        _keep_geom_frame(m, m0, g)
    # 5. Meta-World's mocap weld
    for i in range(m.neq):
        if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            m.eq_data[i, : WELD_DATA.size] = WELD_DATA
    d = mujoco.MjData(m)
    mujoco.mj_setConst(m, d)

    for h in rep.hulls:
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MESH, h[0])
        h[2] = int(m.mesh_graph[m.mesh_graphadr[i]])
    rep.pairs_after = len(_pairs(m))
    rep.contacts_after = contact_slots(m)
    if task is not None:
        for name in ("leftpad_geom", "rightpad_geom", *getattr(task, "touch_geoms", ())):
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
            # a geom that never collides as shipped (coffee's visual 'mug') never "touches"
            # upstream either; only a collision the adaptation removed would be a bug
            if g < 0 or (colliding(m0, g) and not colliding(m, g)):
                raise RuntimeError(f"{task.name}: touch geom {name!r} does not collide after adaptation")
    return m


def _body_name(sgeom, m0, b: int) -> str:
    """A body's name, naming an unnamed one (excludes refer to bodies by name); found
    through one of its geoms (spec geoms are in compile order, spec bodies are not)."""
    name = mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_BODY, b)
    if name:
        return name
    g = int(np.nonzero(m0.geom_bodyid == b)[0][0])
    sb = sgeom[g].parent
    sb.name = f"mjx_body_{b}"
    return sb.name


def _unreachable_body_pairs(m: mujoco.MjModel, robot: set, gripper: set, dist: float, samples: int):
    """Body pairs of one fixture that cannot come within `dist`: two scene bodies without
    free joints (static, or on hinges/slides) below the same child of the world (a reset
    moves a fixture by its root body, so their relative placement is the model's), swept
    over random configurations of the scene's joints within their ranges (plus all range
    ends). Free objects, the gripper and bodies of different fixtures keep all their
    pairs: resets move fixtures, so distances in the XML say nothing about those."""
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)

    def weld_free(b):
        w = m.body_weldid[b]
        return w != 0 and any(
            m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
            for j in range(m.body_jntadr[w], m.body_jntadr[w] + m.body_jntnum[w])
        )

    def top(b):  # the child of the world a body hangs from
        while m.body_parentid[b] != 0:
            b = m.body_parentid[b]
        return b

    # the scene's own joints (not the arm's or the gripper's, not free)
    scene_j = [
        j
        for j in range(m.njnt)
        if m.jnt_bodyid[j] not in robot and m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    ]
    if any(not m.jnt_limited[j] and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE for j in scene_j):
        return []  # an unlimited slide: no sweep bounds this model
    lo = np.array([m.jnt_range[j][0] if m.jnt_limited[j] else -np.pi for j in scene_j])
    hi = np.array([m.jnt_range[j][1] if m.jnt_limited[j] else np.pi for j in scene_j])
    rng = np.random.default_rng(0)
    confs = [lo + (hi - lo) * rng.random(len(scene_j)) for _ in range(samples)]
    if len(scene_j) <= 6:
        confs += [np.where(np.array(c), hi, lo) for c in np.ndindex(*(2,) * len(scene_j))]

    by_body = {}
    for g1, g2, ip in _pairs(m):
        if ip < 0:
            b1, b2 = sorted((int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])))
            by_body.setdefault((b1, b2), []).append((g1, g2))
    scene = lambda b: b not in robot and not weld_free(b)  # noqa: E731
    mind = {(b1, b2): np.inf for b1, b2 in by_body if b1 != 0 and scene(b1) and scene(b2) and top(b1) == top(b2)}
    fromto = np.zeros(6)
    for q in confs:
        for j, v in zip(scene_j, q):
            d.qpos[m.jnt_qposadr[j]] = v
        mujoco.mj_kinematics(m, d)
        for key in mind:
            for g1, g2 in by_body[key]:
                mind[key] = min(mind[key], mujoco.mj_geomDistance(m, d, g1, g2, 10.0, fromto))
    return [k for k, v in mind.items() if v > dist]


def _keep_geom_frame(m: mujoco.MjModel, m0: mujoco.MjModel, g: int) -> None:
    """MuJoCo moves a mesh to its inertial frame and shifts the geom's pos/quat to match.
    Observations read geom frames (Meta-World's object quaternions), so put the geom back
    in the cylinder's frame and move the (private) prism vertices the other way."""
    p1, q1, p0, q0 = m.geom_pos[g], m.geom_quat[g], m0.geom_pos[g], m0.geom_quat[g]
    if np.allclose(p1, p0, atol=1e-9) and (np.allclose(q1, q0, atol=1e-9) or np.allclose(q1, -q0, atol=1e-9)):
        m.geom_pos[g], m.geom_quat[g] = p0, q0
        return
    r1, r0 = np.zeros(9), np.zeros(9)
    mujoco.mju_quat2Mat(r1, q1)
    mujoco.mju_quat2Mat(r0, q0)
    r1, r0 = r1.reshape(3, 3), r0.reshape(3, 3)
    i = m.geom_dataid[g]
    a, n = m.mesh_vertadr[i], m.mesh_vertnum[i]
    v = m.mesh_vert[a : a + n].astype(np.float64)
    # body-frame point: p1 + r1 v = p0 + r0 v'  =>  v' = r0^T (p1 - p0 + r1 v)
    m.mesh_vert[a : a + n] = ((p1 - p0)[None] + v @ r1.T) @ r0
    m.geom_pos[g], m.geom_quat[g] = p0, q0


def hull_deviation(
    m_full: mujoco.MjModel, m_coarse: mujoco.MjModel, mesh: str, n_dirs: int = 4000, seed: int = 0
) -> float:
    """Max over directions of the support-function gap between two hulls of a mesh (m): how
    far the coarse hull falls inside the full one."""

    def hull_verts(mm):
        i = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_MESH, mesh)
        a, gadr = mm.mesh_vertadr[i], mm.mesh_graphadr[i]
        nv = mm.mesh_graph[gadr]
        ids = mm.mesh_graph[gadr + 2 + nv : gadr + 2 + 2 * nv]
        return mm.mesh_vert[a + ids].astype(np.float64)

    d = np.random.default_rng(seed).normal(size=(n_dirs, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h_full = (d @ hull_verts(m_full).T).max(1)
    h_coarse = (d @ hull_verts(m_coarse).T).max(1)
    return float((h_full - h_coarse).max())


def describe(names: Iterable[str] | None = None, options: MjxOptions = MjxOptions()) -> list[dict]:
    """Per task: whether the shipped and the adapted model load in mjx.put_model, and the
    pair/contact-slot counts (used by the test and docs)."""
    from mujoco import mjx

    from .registry import ALL_TASKS

    rows = []
    for name in names or ALL_TASKS:
        path = task_xml(name)
        shipped = mujoco.MjModel.from_xml_path(path)
        try:
            mjx.put_model(shipped)
            ok0 = "ok"
        except NotImplementedError as e:
            ok0 = str(e)
        rep = AdaptReport()
        m = adapt_for_mjx(path, options=options, report=rep)
        mjx.put_model(m)
        rows.append(
            dict(
                task=name,
                shipped=ok0,
                pairs_before=rep.pairs_before,
                pairs_after=rep.pairs_after,
                contacts_before=rep.contacts_before,
                contacts_after=rep.contacts_after,
                prisms=rep.prisms,
                margins=[x[0] for x in rep.margins],
                hulls=rep.hulls,
                disabled=rep.disabled,
            )
        )
    return rows


def task_xml(name: str) -> str:
    """The model file of any of the 50 tasks (ported or not), from metaworld's env class."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    cls = ALL_V3_ENVIRONMENTS[name]
    return cls.model_name.fget(cls.__new__(cls))
