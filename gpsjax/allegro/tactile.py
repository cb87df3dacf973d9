"""Fingertip tactile readings computed in JAX from MJX contact data.

Each fingertip carries ``TAXELS_PER_TIP`` = 23 taxels, unit directions ``d_i`` in the
fingertip frame (origin at the tip sphere centre, z along the finger, +x the palmar side
toward which the finger flexes). As in the thesis code, taxel i reads

    f_i = sum over contacts c on that fingertip geom of max(0, F_n(c) * (1 - angle(d_i, c)))

in newtons, with c the direction of the contact point from the tip centre in the tip frame
(angle in rad, so a taxel ignores contacts more than 1 rad away) and F_n the contact's
normal constraint force. Contacts that MJX keeps in its fixed slots but that are not
active (dist >= includemargin) read zero. MJX's ``tactile`` sensor reads zero and
``touch`` sites are evaluated every physics step (slow), hence this once-per-control-step
computation.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from gpsjax.mjx._quiet import mjx  # MJX without its Warp probe messages

TAXELS_PER_TIP = 23


def thesis_taxel_directions() -> np.ndarray:
    """The 20 directions the thesis's committed sensor code yields [20, 3].

    7 rings at theta = pi (m + 1/2) / 7 with ceil(2 pi sin(theta) / 0.56) points at
    phi = 2 pi n / M, kept when within r of one of three palmar/tip axes.
    """
    axes = [((0.3, 0.0, 0.5), 0.5), ((0.7, 0.0, 0.2), 1.4), ((0.5, 0.0, -0.4), 0.6)]
    out = []
    for m in range(7):
        theta = math.pi * (m + 0.5) / 7
        count = math.ceil(2 * math.pi * math.sin(theta) / 0.56)
        for n in range(count):
            phi = 2 * math.pi * n / count
            d = np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                          math.cos(theta)])
            for axis, radius in axes:
                a = np.asarray(axis) / np.linalg.norm(axis)
                if math.acos(np.clip(d @ a, -1.0, 1.0)) <= radius:
                    out.append(d)
                    break
    return np.array(out)


def taxel_directions() -> np.ndarray:
    """Our 23 taxel directions [23, 3] in the fingertip frame.

    Indices 0-19 are the thesis code's layout (rings from near the apex, tilted palmar, to
    45 deg past the equator on the palmar side, within +-65 deg of +x); 20 is the apex
    (+z, the very tip), 21 and 22 the two lateral sides at the equator (+y, -y), which
    the thesis layout leaves bare and which meet neighbouring fingers and object faces.
    """
    extra = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    return np.concatenate([thesis_taxel_directions(), extra])


TAXEL_DIRECTIONS = taxel_directions()


def tip_geom_ids(model, names: Sequence[str]) -> tuple[int, ...]:
    """Geom ids of the named fingertip geoms (works on MjModel and mjx.Model)."""
    ids = tuple(int(mjx.name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)) for n in names)
    missing = [n for n, i in zip(names, ids) if i < 0]
    if missing:
        raise ValueError(f"fingertip geoms not in the model: {missing}")
    return ids


def readings_from_contacts(
    directions: jax.Array,
    tip_pos: jax.Array,
    tip_mat: jax.Array,
    tip_ids: jax.Array,
    contact_pos: jax.Array,
    contact_geom: jax.Array,
    normal_force: jax.Array,
    frame_offset: float = 0.0,
    xp=jnp,
) -> jax.Array:
    """The reading formula, shared by the JAX path and the NumPy reference.

    directions [K, 3]; tip_pos [P, 3], tip_mat [P, 3, 3] (world frame of each tip geom);
    tip_ids [P]; contact_pos [C, 3] (world), contact_geom [C, 2]; normal_force [C] (zero for
    inactive contacts); frame_offset: sensor origin along the tip z axis (the thesis code
    used the tip link's COM, +0.006 m). Returns [P * K].
    """
    origin = tip_pos + frame_offset * tip_mat[:, :, 2]  # [P, 3]
    rel = contact_pos[:, None, :] - origin[None, :, :]  # [C, P, 3] world
    local = xp.einsum("cpi,pij->cpj", rel, tip_mat)  # R^T rel
    norm = xp.sqrt(xp.sum(local * local, axis=-1, keepdims=True))
    unit = local / xp.maximum(norm, 1e-9)
    cosang = xp.clip(xp.einsum("cpj,kj->cpk", unit, directions), -1.0, 1.0)
    angle = xp.arccos(cosang)  # [C, P, K]
    on_tip = (contact_geom[:, None, 0] == tip_ids[None, :]) | (contact_geom[:, None, 1] == tip_ids[None, :])
    per = xp.maximum(0.0, normal_force[:, None, None] * (1.0 - angle))
    per = xp.where(on_tip[:, :, None], per, 0.0)
    return xp.sum(per, axis=0).reshape(-1)


def contact_normal_forces(mjx_model: mjx.Model, data: mjx.Data) -> jax.Array:
    """Normal force [ncon] of every MJX contact slot, zero where the slot is inactive."""
    contact = data._impl.contact
    adr = np.asarray(contact.efc_address)
    dim = np.asarray(contact.dim)
    if adr.size == 0:
        return jnp.zeros((0,), data.qpos.dtype)
    pyramidal = mjx_model.opt.cone == mjx.ConeType.PYRAMIDAL
    rows = np.where(dim == 1, 1, 2 * (dim - 1)) if pyramidal else np.ones_like(dim)
    width = int(rows.max())
    offs = np.arange(width)[None, :]
    mask = (offs < rows[:, None]) & (adr[:, None] >= 0)
    idx = np.where(mask, adr[:, None] + offs, 0)
    force = jnp.sum(jnp.where(mask, data._impl.efc_force[idx], 0.0), axis=1)
    active = contact.dist < contact.includemargin
    return jnp.where(active, force, 0.0)


def taxel_readings(
    mjx_model: mjx.Model,
    mjx_data: mjx.Data,
    tip_geom_ids: Sequence[int],
    directions: np.ndarray = TAXEL_DIRECTIONS,
    frame_offset: float = 0.0,
) -> jax.Array:
    """Taxel readings [len(tip_geom_ids) * 23] in N from the MJX contacts of ``mjx_data``
    (contacts and constraint forces of the last ``mjx.step`` / ``mjx.forward``)."""
    tips = np.asarray(tip_geom_ids, dtype=np.int32)
    dirs = jnp.asarray(directions, mjx_data.qpos.dtype)
    if tips.size == 0:
        return jnp.zeros((0,), mjx_data.qpos.dtype)
    contact = mjx_data._impl.contact
    if np.asarray(contact.efc_address).size == 0:
        return jnp.zeros((tips.size * dirs.shape[0],), mjx_data.qpos.dtype)
    return readings_from_contacts(
        dirs,
        mjx_data.geom_xpos[tips],
        mjx_data.geom_xmat[tips],
        jnp.asarray(tips),
        contact.pos,
        contact.geom,
        contact_normal_forces(mjx_model, mjx_data),
        frame_offset,
    )


def taxel_readings_numpy(
    mj_model: mujoco.MjModel,
    mj_data: mujoco.MjData,
    tip_geom_ids: Sequence[int],
    directions: np.ndarray = TAXEL_DIRECTIONS,
    frame_offset: float = 0.0,
) -> np.ndarray:
    """The same readings from MuJoCo C's contacts (``mj_contactForce``): the reference."""
    tips = np.asarray(tip_geom_ids, dtype=np.int64)
    n = mj_data.ncon
    pos = np.zeros((n, 3))
    geom = np.zeros((n, 2), np.int64)
    fn = np.zeros(n)
    f6 = np.zeros(6)
    for i in range(n):
        c = mj_data.contact[i]
        mujoco.mj_contactForce(mj_model, mj_data, i, f6)
        pos[i], geom[i] = c.pos, c.geom
        fn[i] = f6[0] if (c.exclude == 0 and c.efc_address >= 0) else 0.0
    mat = mj_data.geom_xmat[tips].reshape(-1, 3, 3)
    return readings_from_contacts(np.asarray(directions), mj_data.geom_xpos[tips], mat, tips,
                                  pos, geom, fn, frame_offset, xp=np)
