"""Taxel layout, the reading formula, and JAX readings against MuJoCo C's contacts."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim_fixtures as sf
from gpsjax.allegro import hand, tactile

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow

# cylinder scene: the index fingertip's palmar side pressed ~0.8 mm into the cylinder
TIP_PRESS = np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.4067, 1.2957, 0.1] + [0.0] * 8)
INDEX = slice(23, 46)


def test_layout():
    d = tactile.TAXEL_DIRECTIONS
    assert d.shape == (23, 3) and len(hand.TIP_GEOMS) * 23 == hand.N_TAXELS == 92
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.min(np.linalg.norm(d[:, None] - d[None], axis=-1) + 10 * np.eye(23)) > 0.2
    # the thesis code's 20 (facts sheet, theta: phi list), then apex and the two sides
    rings = {0.2244: [0], 0.6732: [0, 0.8976, 5.3856],
             1.1220: [0, 0.5712, 1.1424, 5.1408, 5.7120],
             1.5708: [0, 0.5236, 1.0472, 5.2360, 5.7596],
             2.0196: [0, 0.5712, 1.1424, 5.1408, 5.7120], 2.4684: [0]}
    expect = [(t, p) for t, ps in rings.items() for p in ps]
    theta = np.arccos(d[:20, 2])
    phi = np.mod(np.arctan2(d[:20, 1], d[:20, 0]), 2 * np.pi)
    np.testing.assert_allclose(np.c_[theta, phi], expect, atol=1e-4)
    np.testing.assert_allclose(d[20:], [[0, 0, 1], [0, 1, 0], [0, -1, 0]])
    assert (d[:, 0] > -1e-12).all()  # nothing on the back (dorsal) side


def test_formula_synthetic():
    """One contact straight over taxel 5 with 2 N, one inactive slot, one on another tip."""
    dirs = tactile.TAXEL_DIRECTIONS
    tip_pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # tip 0 turned 90 deg
    tip_mat = np.stack([rot, np.eye(3)])
    pos = np.array([0.012 * rot @ dirs[5], [0.0, 0.0, 0.012], [1.0, 0.0, 0.012]])
    geom = np.array([[7, 3], [3, 7], [9, 4]])
    force = np.array([2.0, 0.0, 1.0])
    for xp in (np, jnp):
        r = np.asarray(tactile.readings_from_contacts(
            xp.asarray(dirs), xp.asarray(tip_pos), xp.asarray(tip_mat), xp.asarray([3, 4]),
            xp.asarray(pos), xp.asarray(geom), xp.asarray(force), xp=xp)).reshape(2, 23)
        ang = np.arccos(np.clip(dirs @ dirs[5], -1, 1))
        np.testing.assert_allclose(r[0], 2.0 * np.maximum(0.0, 1.0 - ang), atol=1e-5)
        assert r[0, 5] == pytest.approx(2.0, abs=1e-5)
        assert (r[0][ang > 1.0] == 0).all()
        np.testing.assert_allclose(r[1], np.maximum(0.0, 1.0 - np.arccos(np.clip(dirs[:, 2], -1, 1))), atol=1e-5)


@pytest.fixture(scope="module")
def press_run():
    mj_model, _ = sf.scene("cylinder")
    centre = mj_model.body_pos[mj_model.body("cylinder_base").id]
    cond = np.concatenate([sf.full_qpos(mj_model, TIP_PRESS), centre])
    conds = np.stack([cond] * sf.B)
    us = np.zeros((sf.B, sf.T, mj_model.nu))
    us[:, :, 5:8] = 0.05  # index keeps pressing
    us[1, :, 5:8] = 0.1
    return mj_model, conds, us, sf.rollout("cylinder")(conds, us)


def test_pressed_tip_matches_c(press_run):
    mj_model, conds, us, out = press_run
    for b in range(sf.B):
        ref, _ = sf.c_rollout(mj_model, conds[b], us[b])
        # same state (reset = mj_forward at the same qpos): tight
        np.testing.assert_allclose(out["taxels0"][b], ref["taxels0"], atol=2e-4, rtol=2e-3)
        # after 3 control steps of MJX vs C physics: the states differ by ~1e-6
        np.testing.assert_allclose(out["taxels"][b], ref["taxels"], atol=2e-3, rtol=1e-2)
        print("reset taxels max", ref["taxels0"].max(), "err", np.abs(out["taxels0"][b] - ref["taxels0"]).max(),
              "| later max", ref["taxels"].max(), "err", np.abs(out["taxels"][b] - ref["taxels"]).max())


def test_pressed_tip_reads_over_contact_only(press_run):
    mj_model, conds, _, out = press_run
    index = out["taxels0"][0][INDEX]
    others = np.delete(out["taxels0"][0], np.arange(23, 46))
    assert (others == 0).all()
    # the contact sits on the palmar side of the tip (+x in the tip frame)

    d = mujoco.MjData(mj_model)
    d.qpos[:] = conds[0][: mj_model.nq]
    d.mocap_pos[:] = conds[0][mj_model.nq:].reshape(1, 3)
    mujoco.mj_forward(mj_model, d)
    g = mj_model.geom("index_tip").id
    rel = d.geom_xmat[g].reshape(3, 3).T @ (d.contact[0].pos - d.geom_xpos[g])
    cdir = rel / np.linalg.norm(rel)
    ang = np.arccos(np.clip(tactile.TAXEL_DIRECTIONS @ cdir, -1, 1))
    assert cdir[0] > 0.5 and index.sum() > 0.5  # newtons
    assert index[np.argmin(ang)] == index.max() or index[np.argmin(ang)] > 0.8 * index.max()
    assert (index[ang > 1.0] == 0).all() and (ang > 1.0).sum() >= 5  # far side reads zero
    assert (out["taxels"][:, :, INDEX].sum(-1) > 0).all()  # still pressing after each step


def test_no_contact_reads_zero():
    mj_model, _ = sf.scene("finger")
    q = np.array([0.3, 0.5, 0.3, 0.3] + [0.0, 0.25, 0.25, 0.25] * 3)
    cond = np.stack([sf.full_qpos(mj_model, q)] * sf.B)
    out = sf.rollout("finger")(cond, np.zeros((sf.B, sf.T, mj_model.nu)))
    assert (out["taxels0"] == 0).all() and (out["taxels"] == 0).all()
    ref, d = sf.c_rollout(mj_model, cond[0], np.zeros((sf.T, mj_model.nu)))
    assert d.ncon == 0 and (ref["taxels"] == 0).all()
