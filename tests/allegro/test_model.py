"""The MJCF hand and scenes against the reference numbers (no MJX compilation here)."""

import importlib.util

import mujoco
import numpy as np
import pytest

from gpsjax.allegro import hand
from gpsjax.mjx import model

# allegro-hand-numbers.md, joints in actuator (thesis) order: (axis, range)
FINGER_JOINTS = [((0, 0, 1), (-0.47, 0.47)), ((0, 1, 0), (-0.196, 1.61)),
                 ((0, 1, 0), (-0.174, 1.709)), ((0, 1, 0), (-0.227, 1.618))]
THUMB_JOINTS = [((0, 0, 1), (-0.105, 1.163)), ((-1, 0, 0), (0.263, 1.396)),  # twist, proximal
                ((0, 1, 0), (-0.189, 1.644)), ((0, 1, 0), (-0.162, 1.719))]
# thesis-setup-facts.md §1: tip centres in the hand frame at q = 0
TIPS_AT_ZERO = {"thumb": (-0.0132, 0.1677, -0.0861), "index": (0, 0.0553, 0.1334),
                "middle": (0, 0, 0.1362), "small": (0, -0.0553, 0.1334)}
HAND_MASS = 0.955
SCENE_NAMES = ("hand", "finger", "cylinder", "cuboid")


def _mj(name, **kw):
    return hand.load_hand(hand.scene_path(name), **kw)[0]


def test_committed_xml_is_generated():
    spec = importlib.util.spec_from_file_location("generate", model.MODELS_DIR / "generate.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    for fname, text in gen.build_all().items():
        assert (model.MODELS_DIR / fname).read_text() == text, f"{fname} is stale: run models/generate.py"


def test_joints_axes_ranges_and_order():
    m = _mj("hand")
    assert m.njnt == 16 and m.nu == 16 and (m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE).all()
    expect = THUMB_JOINTS + FINGER_JOINTS * 3
    for i, name in enumerate(hand.HAND_JOINTS):
        j = m.joint(name)
        axis, rng = expect[i]
        np.testing.assert_allclose(j.axis, axis)
        np.testing.assert_allclose(j.range, rng)
        assert m.jnt_limited[j.id]
        assert m.actuator(i).name == name and m.actuator_trnid[i, 0] == j.id  # thesis order
    # qpos follows the tree: the thumb's base (proximal) joint comes before its twist
    assert list(hand.hand_qpos_index(m)[:4]) == [1, 0, 2, 3]


def test_masses_and_inertia():
    m = _mj("hand")
    assert m.body_subtreemass[m.body("palm").id] == pytest.approx(HAND_MASS, abs=0.002)
    assert m.body("index_proximal").mass[0] == pytest.approx(0.065)
    assert m.body("thumb_tip").mass[0] == pytest.approx(0.0168)
    # geometry-derived link inertia (far below the URDF's 0.001) plus armature on the joints
    links = [b for b in range(m.nbody) if m.body_jntnum[b] == 1]
    assert m.body_inertia[links].max() < 5e-5
    np.testing.assert_allclose(m.dof_armature, hand.DEFAULT_ARMATURE)
    np.testing.assert_allclose(m.dof_damping, hand.DEFAULT_DAMPING)
    # THESIS_ARMATURE = 0.001 kg m^2 per (URDF) link a joint moves
    for i, name in enumerate(hand.HAND_JOINTS):
        body = m.jnt_bodyid[m.joint(name).id]
        moved = sum(1 for b in range(m.nbody) if _is_descendant(m, b, body))
        assert hand.THESIS_ARMATURE[i] == pytest.approx(0.001 * moved), name


def _is_descendant(m, b, root):
    while b > 0:
        if b == root:
            return True
        b = m.body_parentid[b]
    return False


def test_fingertips_at_zero_match_thesis_fk():
    m = _mj("hand")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for finger, pos in TIPS_AT_ZERO.items():
        g = m.geom(f"{finger}_tip")
        assert g.type[0] == mujoco.mjtGeom.mjGEOM_SPHERE and g.size[0] == pytest.approx(0.012)
        np.testing.assert_allclose(d.geom_xpos[g.id], pos, atol=2e-4)


def test_torque_limit_parameter_symmetric():
    for limit in (0.1, 0.7):
        m = _mj("finger", torque_limit=limit)
        assert m.actuator_ctrllimited.all()
        np.testing.assert_allclose(m.actuator_ctrlrange, np.tile([-limit, limit], (16, 1)))
        assert model.torque_limit(m) == pytest.approx(limit)
    with pytest.raises(ValueError):
        _mj("finger", torque_limit=-1.0)


def test_parameters_and_solver_overrides():
    arm = np.linspace(1e-4, 2e-3, 16)
    m = _mj("cylinder", armature=arm, damping=0.02, iterations=5, ls_iterations=7, cone="elliptic",
            eulerdamp=True, warmstart=False, max_contact_points=12, max_geom_pairs=6, solver="cg")
    np.testing.assert_allclose(m.dof_armature[hand.hand_dof_index(m)], arm)
    np.testing.assert_allclose(m.dof_damping[hand.hand_dof_index(m)], 0.02)
    hinge = m.joint("cylinder_hinge")
    assert m.dof_armature[hinge.dofadr[0]] == 0 and m.dof_frictionloss[hinge.dofadr[0]] == 1e-5
    assert (m.opt.iterations, m.opt.ls_iterations) == (5, 7)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART
    assert not _mj("cylinder").opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART
    assert m.numeric("max_contact_points").data[0] == 12
    assert m.numeric("max_geom_pairs").data[0] == 6
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_CG


def test_bad_files_raise_one_line_value_error(tmp_path):
    with pytest.raises(ValueError, match="not found") as err:
        model.load_model(tmp_path / "nope.xml")
    assert "\n" not in str(err.value)
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='sphere'/></body></mujoco>")
    with pytest.raises(ValueError, match="malformed") as err:
        model.load_model(bad)
    assert "\n" not in str(err.value)
    # MuJoCo's whole message on the line: which element, on which line of the file.
    bad.write_text("<mujoco>\n<worldbody>\n<body>\n</mujoco>\n")
    with pytest.raises(ValueError, match=r"malformed model file .*Line number=3.*name=body") as err:
        model.load_model(bad)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="is a directory, not an MJCF file"):
        model.load_model(tmp_path)
    with pytest.raises(ValueError, match="^the model path is empty$"):
        model.load_model("")


def test_contact_filtering_and_friction():
    for name in SCENE_NAMES:
        m = _mj(name)
        assert (m.geom_contype == 0).all() and (m.geom_conaffinity == 0).all()  # pairs only
        finger_of = {}
        for g in range(m.ngeom):
            gname = m.geom(g).name
            finger_of[g] = next((f for f in hand.FINGERS if gname.startswith(f + "_")), gname)
        for p in range(m.npair):
            g1, g2 = m.pair_geom1[p], m.pair_geom2[p]
            f1, f2 = finger_of[g1], finger_of[g2]
            assert f1 != f2  # no same-finger contacts
            assert {f1, f2} != {"palm"} and not ({f1, f2} & {"palm"} and {f1, f2} & set(hand.FINGERS))
            tip = [m.geom(g).name.endswith("_tip") for g in (g1, g2)]
            objects = {"cylinder", "cuboid", "floor"}
            mu = {True: 0.8, False: 0.5}
            if {f1, f2} == {"floor", "cuboid"}:
                expect = 1.5
            elif {f1, f2} & objects:
                hand_geom = g1 if finger_of[g2] in objects else g2
                expect = 1.5 * (0.8 if m.geom(hand_geom).name.endswith("_tip") else 0.5)
            else:
                expect = mu[tip[0]] * mu[tip[1]]
            assert m.pair_friction[p, 0] == pytest.approx(expect), (m.geom(g1).name, m.geom(g2).name)
            assert m.pair_dim[p] == 3
        # every tip can touch every other finger's tip
        tips = {m.geom(t).id for t in hand.TIP_GEOMS}
        pairs = {frozenset((a, b)) for a, b in zip(m.pair_geom1, m.pair_geom2)}
        assert all(frozenset((a, b)) in pairs for a in tips for b in tips if a < b)


def test_scenes():
    for name in SCENE_NAMES:
        m = _mj(name)
        assert m.opt.timestep == 0.001 and m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
        assert m.opt.iterations == 2 and m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert _mj("finger").opt.gravity[2] == pytest.approx(-9.81)
    assert _mj("cuboid").opt.gravity[2] == pytest.approx(-9.81)
    assert not _mj("cylinder").opt.gravity.any()

    m = _mj("cylinder")
    assert m.nq == 17 and m.nmocap == 1
    hinge = m.joint("cylinder_hinge")
    assert hinge.type[0] == mujoco.mjtJoint.mjJNT_HINGE and m.body(m.jnt_bodyid[hinge.id]).name == "cylinder"
    np.testing.assert_allclose(hinge.axis, [0, 0, 1])
    g = m.geom("cylinder")
    assert g.type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
    np.testing.assert_allclose(g.size[:2], [0.025, 0.1])
    assert m.body("cylinder").mass[0] == pytest.approx(0.005)
    np.testing.assert_allclose(m.body("cylinder").inertia, [1.899e-5, 1.899e-5, 2.613e-6])
    pos, _ = hand.object_to_world(m, [0.1, -0.02, 0.025])
    np.testing.assert_allclose(m.body("cylinder_base").pos, pos)

    m = _mj("cuboid")
    assert m.nq == 23 and m.nv == 22 and m.jnt_type[m.joint("cuboid_free").id] == mujoco.mjtJoint.mjJNT_FREE
    g = m.geom("cuboid")
    np.testing.assert_allclose(g.size, [0.025, 0.025, 0.1])
    assert m.body("cuboid").mass[0] == pytest.approx(0.005)
    np.testing.assert_allclose(m.body("cuboid").inertia, [1.771e-5, 1.771e-5, 2.083e-6], rtol=2e-3)
    palm_z = m.body("palm").pos[2]
    assert palm_z - m.geom("floor").pos[2] == pytest.approx(0.5)
    for marker in ("top_ne", "top_sw", "bottom_nw", "bottom_se"):
        assert m.site(marker).bodyid[0] == m.body("cuboid").id
        assert m.site("target_" + marker).bodyid[0] == m.body("target").id
    # object frame: obj z is world up, obj x is the hand's x (world -x)
    _, rot = hand.object_frame(m)
    np.testing.assert_allclose(rot, np.diag([-1.0, -1.0, 1.0]), atol=1e-9)
    # target pose in the world (facts sheet, hand moved from y = -3 to y = 0)
    np.testing.assert_allclose(m.body("target").pos, [-0.1, 0.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(m.body("target").quat, [0.0906, 0.0375, 0.3808, 0.9194], atol=2e-4)


def test_hand_rests_stably_in_mujoco_c():
    """Zero torque under gravity for 1 s: finite, joints within range (+ soft margin)."""
    m = _mj("finger")
    d = mujoco.MjData(m)
    qi = hand.hand_qpos_index(m)
    d.qpos[qi] = np.array([0.3, 0.5, 0.3, 0.3] + [0.0, 0.25, 0.25, 0.25] * 3)
    for _ in range(1000):
        mujoco.mj_step(m, d)
    assert np.isfinite(d.qpos).all() and np.abs(d.qvel).max() < 1.0
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    assert ((d.qpos >= lo - 0.02) & (d.qpos <= hi + 0.02)).all()


def test_all_scenes_put_model_with_contact_cap():
    from mujoco import mjx

    for name, cap in zip(SCENE_NAMES, (16, 16, 16, 24)):
        mj_model, mjx_model = hand.load_hand(hand.scene_path(name))
        assert mjx_model.nq == mj_model.nq
        assert mj_model.numeric("max_contact_points").data[0] == cap
        assert mjx.make_data(mjx_model)._impl.ncon == cap < mj_model.npair
