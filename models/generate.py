"""Writes the MJCF files of this folder: the Allegro right hand V3 and its three scenes.

Run ``python models/generate.py`` after changing a number here; ``tests/allegro/test_model.py``
checks that the committed XML equals what this script writes.

Why a generator rather than one included hand file: every scene needs explicit contact
``<pair>``s (MuJoCo combines geom frictions by max, the thesis's Bullet multiplied them,
so tip-object 1.2 / link-object 0.75 / link-link 0.25 can only be set per pair) and the
pair lists differ per scene (which hand geoms can reach which object). The hand's
finger-vs-finger pair list is found once here by sampling joint space with MuJoCo's own
collision detector (pairs that never come within ``PAIR_MARGIN`` are left out). Every
scene file is standalone (no includes), so ``gpsjax.mjx.model.load_model`` reads one path.

Numbers: the Allegro hand's published kinematics and Drake's masses, and the thesis'
setup (frames, friction, objects; "the facts sheet" below). Lengths m, angles rad, masses kg.
"""

from __future__ import annotations

import itertools
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent

# --------------------------------------------------------------------------- hand numbers
FINGERS = ("thumb", "index", "middle", "small")  # thesis order; "small" is the ring finger
ROLES = ("twist", "proximal", "middle", "distal")  # thesis per-finger action order

PALM_BOX_HALF = (0.0204, 0.0565, 0.0475)
PALM_BOX_POS = (-0.0093, 0.0, -0.0475)
PALM_MASS = 0.4154

LINK_RADIUS = 0.010  # phalanx capsules (URDF boxes are 0.0196 x 0.0275)
THUMB_BASE_RADIUS = 0.012  # thumb metacarpal capsule (URDF box 0.0358 x 0.034 x 0.0455)
TIP_RADIUS = 0.012
TIP_MASS = 0.0168

# finger bases in the palm frame (= URDF base_link frame): pos, quat wxyz
FINGER_BASE = {
    "index": ((0.0, 0.0435, -0.001542), (0.999048, -0.0436194, 0.0, 0.0)),
    "middle": ((0.0, 0.0, 0.0007), (1.0, 0.0, 0.0, 0.0)),
    "small": ((0.0, -0.0435, -0.001542), (0.999048, 0.0436194, 0.0, 0.0)),
}
# index / middle / small chain: (body, joint role, axis, range, link vector, mass)
FINGER_CHAIN = (
    ("metacarpal", "twist", (0, 0, 1), (-0.47, 0.47), (0, 0, 0.0164), 0.0119),
    ("proximal", "proximal", (0, 1, 0), (-0.196, 1.61), (0, 0, 0.054), 0.065),
    ("middle", "middle", (0, 1, 0), (-0.174, 1.709), (0, 0, 0.0384), 0.0355),
    ("distal", "distal", (0, 1, 0), (-0.227, 1.618), (0, 0, 0.0267), 0.0096),
)
THUMB_BASE = ((-0.0182, 0.019333, -0.045987), (0.477714, -0.521334, -0.521334, -0.477714))
# thumb chain: the first joint (axis -x) is the thesis's thumb "proximal", the second "twist"
THUMB_CHAIN = (
    ("metacarpal", "proximal", (-1, 0, 0), (0.263, 1.396), (-0.027, 0.005, 0.0399), 0.0176),
    ("proximal", "twist", (0, 0, 1), (-0.105, 1.163), (0, 0, 0.0177), 0.0119),
    ("middle", "middle", (0, 1, 0), (-0.189, 1.644), (0, 0, 0.0514), 0.038),
    ("distal", "distal", (0, 1, 0), (-0.162, 1.719), (0, 0, 0.0423), 0.0388),
)

TORQUE_LIMIT = 0.7  # hardware limit; gpsjax.mjx.model.load_model overrides it
DAMPING = 0.015  # Drake's joint damping
ARMATURE = 0.001  # reflected motor inertia stand-in for the URDF's 0.001 kg m^2 links

# Bullet multiplies per-body friction coefficients; these are the products (facts sheet)
MU_TIP, MU_LINK, MU_OBJECT, MU_GROUND = 0.8, 0.5, 1.5, 1.0

# --------------------------------------------------------------------------- scene numbers
HAND_QUAT = (0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5))  # thesis RPY (pi/2, 0, pi): fingers -> world +y
HAND_POS = {"finger": (0.0, 0.0, 0.1), "cylinder": (0.0, 0.0, 0.1), "cuboid": (0.0, 0.0, 0.5)}
OBJECT_FRAME_QUAT = (0.0, 0.0, 0.0, 1.0)  # hand pose o Rx(-pi/2) = Rz(pi) in the world

CYL_RADIUS, CYL_LENGTH, CYL_MASS = 0.025, 0.2, 0.005
CYL_INERTIA = (1.899e-5, 1.899e-5, 2.613e-6)  # thesis (pybullet-recomputed) values
CYL_STRIPE_HALF = 0.002  # visual stripe on the cylinder surface (render only)
CYL_FRICTIONLOSS = 1e-5  # thesis: velocity motor with target 0 and max 1e-5 N m
CYL_CENTRE_OBJ = (0.1, -0.02, 0.025)  # obj frame; joint 0.125 above the base at z = -0.1
CYL_RANGE_X, CYL_RANGE_Y = (0.095, 0.105), (-0.06, 0.02)  # thesis placement (obj frame)

CUBOID_HALF, CUBOID_MASS = (0.025, 0.025, 0.1), 0.005
CUBOID_START_OBJ = (0.1, 0.0, 0.0)
CUBOID_TARGET_OBJ, CUBOID_TARGET_RPY = (0.1, 0.0, 0.0), (np.pi / 4, 0.0, -np.pi / 16)
CUBOID_VIEW_CENTRE_OBJ, CUBOID_VIEW_EXTENT = (0.08, 0.0, -0.08), 0.4  # free camera (renders only)
MARKERS = (("top_ne", (1, 1, 1)), ("top_sw", (-1, -1, 1)),
           ("bottom_nw", (-1, 1, -1)), ("bottom_se", (1, -1, -1)))

# MJX contact slots kept per step (closest first); C-equivalent while no more touch at once
MAX_CONTACTS = {"finger": 16, "cylinder": 16, "cuboid": 24}

PAIR_MARGIN = 0.004  # keep a geom pair if it ever comes this close in the samples
N_SAMPLES = 20000


def fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in values)


def joint_name(finger: str, role: str) -> str:
    return f"{finger}_{role}"


def actuator_joints() -> list[str]:
    """Joint names in actuator (= thesis action) order."""
    return [joint_name(f, r) for f in FINGERS for r in ROLES]


def chain(finger: str):
    return THUMB_CHAIN if finger == "thumb" else FINGER_CHAIN


def link_geoms(finger: str) -> list[str]:
    """Collision geom names of one finger, base to tip."""
    return [f"{finger}_{body}" for body, *_ in chain(finger)] + [f"{finger}_tip"]


def tip_geoms() -> list[str]:
    return [f"{f}_tip" for f in FINGERS]


# --------------------------------------------------------------------------- MJCF text
def hand_body_xml(hand_pos, hand_quat, indent: str) -> str:
    """The palm body and the four finger chains (thumb first, so qpos starts with it)."""
    lines = [
        f'<body name="palm" pos="{fmt(hand_pos)}" quat="{fmt(hand_quat)}" childclass="allegro">',
        f'  <geom name="palm" class="palm" type="box" size="{fmt(PALM_BOX_HALF)}" '
        f'pos="{fmt(PALM_BOX_POS)}" mass="{PALM_MASS}"/>',
    ]
    for finger in FINGERS:
        base_pos, base_quat = THUMB_BASE if finger == "thumb" else FINGER_BASE[finger]
        depth = 1
        for k, (body, role, axis, rng, vec, mass) in enumerate(chain(finger)):
            pad = "  " * depth
            pos = base_pos if k == 0 else chain(finger)[k - 1][4]
            quat = f' quat="{fmt(base_quat)}"' if k == 0 else ""
            radius = THUMB_BASE_RADIUS if (finger, body) == ("thumb", "metacarpal") else LINK_RADIUS
            lines += [
                f'{pad}<body name="{finger}_{body}" pos="{fmt(pos)}"{quat}>',
                f'{pad}  <joint name="{joint_name(finger, role)}" axis="{fmt(axis)}" range="{fmt(rng)}"/>',
                f'{pad}  <geom name="{finger}_{body}" class="link" size="{radius}" '
                f'fromto="0 0 0 {fmt(vec)}" mass="{mass}"/>',
            ]
            depth += 1
        pad = "  " * depth
        lines += [
            f'{pad}<body name="{finger}_tip" pos="{fmt(chain(finger)[-1][4])}">',
            f'{pad}  <geom name="{finger}_tip" class="tip" size="{TIP_RADIUS}" mass="{TIP_MASS}"/>',
            f"{pad}</body>",
        ]
        for d in range(depth - 1, 0, -1):
            lines.append("  " * d + "</body>")
    lines.append("</body>")
    return "\n".join(indent + line for line in lines)


def header(model_name: str, gravity: float, max_contacts: int) -> str:
    return f"""<mujoco model="{model_name}">
  <!-- Generated by models/generate.py from the reference numbers; do not edit by hand. -->
  <compiler angle="radian" autolimits="true"/>
  <!-- Solver choices are explained in docs/model.md. -->
  <option timestep="0.001" iterations="2" ls_iterations="4" cone="pyramidal"
          gravity="0 0 {gravity}">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <!-- MJX only: constraint rows for the {max_contacts} closest of all candidate contacts
         (MuJoCo C ignores it; identical physics while at most that many touch at once). -->
    <numeric name="max_contact_points" data="{max_contacts}"/>
  </custom>
  <default>
    <default class="allegro">
      <joint type="hinge" damping="{DAMPING}" armature="{ARMATURE}"/>
      <!-- No bitmask collisions: every contact comes from an explicit pair below. -->
      <geom contype="0" conaffinity="0" condim="3" rgba="0.2 0.2 0.2 1"/>
      <motor ctrlrange="{-TORQUE_LIMIT} {TORQUE_LIMIT}"/>
      <default class="palm"><geom rgba="0.15 0.15 0.15 1"/></default>
      <default class="link"><geom type="capsule"/></default>
      <default class="tip"><geom type="sphere" rgba="0.9 0.9 0.9 1"/></default>
    </default>
    <default class="object">
      <geom contype="0" conaffinity="0" condim="3" rgba="0.8 0.5 0.2 1"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2"/>
    </default>
  </default>
"""


def actuators_xml() -> str:
    lines = ["  <actuator>"]
    for name in actuator_joints():
        lines.append(f'    <motor name="{name}" joint="{name}" class="allegro"/>')
    lines.append("  </actuator>")
    return "\n".join(lines) + "\n"


def pair_xml(g1: str, g2: str, mu: float) -> str:
    return f'    <pair geom1="{g1}" geom2="{g2}" condim="3" friction="{mu:.4g} {mu:.4g} 0.005 0.0001 0.0001"/>'


def hand_mu(geom: str) -> float:
    return MU_TIP if geom.endswith("_tip") else MU_LINK


def contact_xml(hand_pairs, object_pairs) -> str:
    lines = ["  <contact>", "    <!-- finger vs other finger (Bullet friction products) -->"]
    lines += [pair_xml(a, b, hand_mu(a) * hand_mu(b)) for a, b in hand_pairs]
    if object_pairs:
        lines.append("    <!-- object vs hand / floor -->")
        lines += [pair_xml(a, b, mu) for a, b, mu in object_pairs]
    lines.append("  </contact>")
    return "\n".join(lines) + "\n"


def object_frame_site(hand_pos, hand_quat) -> str:
    """The thesis's object frame: hand pose o Rx(-pi/2) (obj z = world up in the scenes)."""
    quat = quat_mul(hand_quat, (np.cos(-np.pi / 4), np.sin(-np.pi / 4), 0.0, 0.0))
    quat = np.where(np.abs(quat) < 1e-9, 0.0, quat)
    return (f'    <site name="object_frame" pos="{fmt(hand_pos)}" quat="{fmt(quat)}" '
            f'size="0.005" group="5"/>\n')


# --------------------------------------------------------------------------- geometry helpers
def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_rpy(roll, pitch, yaw):
    """Extrinsic XYZ (pybullet getQuaternionFromEuler): Rz(yaw) Ry(pitch) Rx(roll)."""
    qx = np.array([np.cos(roll / 2), np.sin(roll / 2), 0, 0])
    qy = np.array([np.cos(pitch / 2), 0, np.sin(pitch / 2), 0])
    qz = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    return quat_mul(qz, quat_mul(qy, qx))


def obj_to_world(hand_pos, pos_obj):
    """Object frame (Rz(pi) at the hand position) to world."""
    p = np.asarray(pos_obj, float)
    return np.asarray(hand_pos, float) + np.array([-p[0], -p[1], p[2]])


# --------------------------------------------------------------------------- pair sampling
def _sample_close_pairs(xml: str, candidates, n_samples: int, seed: int, set_object=None):
    """Candidate geom pairs that come within PAIR_MARGIN in random joint configurations."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    ids = [(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, a),
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, b)) for a, b in candidates]
    hinge = [j for j in range(m.njnt) if m.jnt_bodyid[j] != 0 and m.jnt_limited[j]]
    lo, hi = m.jnt_range[hinge, 0], m.jnt_range[hinge, 1]
    adr = m.jnt_qposadr[hinge]
    rng = np.random.default_rng(seed)
    close = np.zeros(len(candidates), bool)
    for _ in range(n_samples):
        d.qpos[adr] = rng.uniform(lo, hi)
        if set_object is not None:
            set_object(m, d, rng)
        mujoco.mj_kinematics(m, d)
        for k, (g1, g2) in enumerate(ids):
            if not close[k] and mujoco.mj_geomDistance(m, d, g1, g2, PAIR_MARGIN, None) < PAIR_MARGIN:
                close[k] = True
    return [c for c, keep in zip(candidates, close) if keep]


def hand_pairs(n_samples: int = N_SAMPLES):
    """Finger-vs-other-finger geom pairs that can touch (as in the thesis: no palm-finger,
    no same-finger contacts)."""
    candidates = [(a, b) for f1, f2 in itertools.combinations(FINGERS, 2)
                  for a in link_geoms(f1) for b in link_geoms(f2)]
    xml = hand_scene_xml("probe", HAND_POS["finger"], -9.81, [], [], "")
    return _sample_close_pairs(xml, candidates, n_samples, seed=0)


# --------------------------------------------------------------------------- scenes
def hand_scene_xml(model_name, hand_pos, gravity, hpairs, opairs, world_extra,
                   hand_quat=HAND_QUAT, max_contacts=MAX_CONTACTS["finger"], top_extra=""):
    return (header(model_name, gravity, max_contacts)
            + top_extra
            + "  <worldbody>\n"
            + '    <light name="top" pos="0 0 1.5" dir="0 0 -1"/>\n'
            + object_frame_site(hand_pos, hand_quat)
            + hand_body_xml(hand_pos, hand_quat, "    ") + "\n"
            + world_extra
            + "  </worldbody>\n"
            + (contact_xml(hpairs, opairs) if (hpairs or opairs) else "")
            + actuators_xml()
            + "</mujoco>\n")


def cylinder_world(hand_pos) -> str:
    centre = obj_to_world(hand_pos, CYL_CENTRE_OBJ)
    half = CYL_LENGTH / 2
    return f"""    <!-- Fixed base = mocap body at the cylinder centre: a condition sets data.mocap_pos. -->
    <body name="cylinder_base" mocap="true" pos="{fmt(centre)}">
      <body name="cylinder">
        <joint name="cylinder_hinge" type="hinge" axis="0 0 1" frictionloss="{CYL_FRICTIONLOSS}"/>
        <inertial pos="0 0 0" mass="{CYL_MASS}" diaginertia="{fmt(CYL_INERTIA)}"/>
        <!-- Collision capsule: the cylinder's radius and straight length; MJX collides
             capsules analytically (a true cylinder needs the slow SDF path). Group 3, hidden
             in renders: the translucent visual cylinder shows the shape and both stripes. -->
        <geom name="cylinder" class="object" type="capsule" size="{CYL_RADIUS} {half}" mass="0" group="3"/>
        <geom name="cylinder_visual" class="visual" type="cylinder" size="{CYL_RADIUS} {half}"
              mass="0" rgba="0.8 0.5 0.2 0.4"/>
        <!-- Visual stripe along the surface, a body of its own (welded): shows the cylinder
             angle, and alone makes render.py's target ghost; no collision, no mass. -->
        <body name="cylinder_stripe">
          <geom name="cylinder_stripe" class="visual" type="box" size="{CYL_STRIPE_HALF} {CYL_STRIPE_HALF} {half}"
                pos="{CYL_RADIUS} 0 0" mass="0" rgba="0.9 0.1 0.1 1"/>
        </body>
      </body>
    </body>
"""


def cuboid_world(hand_pos) -> str:
    start = obj_to_world(hand_pos, CUBOID_START_OBJ)
    target = obj_to_world(hand_pos, CUBOID_TARGET_OBJ)
    tquat = quat_mul(OBJECT_FRAME_QUAT, quat_rpy(*CUBOID_TARGET_RPY))
    half = np.asarray(CUBOID_HALF)
    sites = "".join(f'      <site name="{{p}}{n}" pos="{fmt(half * s)}" size="0.003"/>\n'
                    for n, s in MARKERS)
    return f"""    <geom name="floor" class="object" type="plane" size="1 1 0.05" rgba="0.6 0.6 0.6 1"/>
    <body name="cuboid" pos="{fmt(start)}" quat="{fmt(OBJECT_FRAME_QUAT)}">
      <freejoint name="cuboid_free"/>
      <geom name="cuboid" class="object" type="box" size="{fmt(half)}" mass="{CUBOID_MASS}"/>
{sites.format(p="")}    </body>
    <!-- Static target pose (thesis: obj (0.1, 0, 0), RPY (pi/4, 0, -pi/16)): its marker sites
         only. scripts/render.py draws the transparent target box (tasks/cuboid.py's ghost);
         a geom here as well would be drawn twice in the same place. -->
    <body name="target" pos="{fmt(target)}" quat="{fmt(tquat)}">
{sites.format(p="target_")}    </body>
"""


def cuboid_statistic(hand_pos) -> str:
    """The free camera's centre and extent (render.py's default view): the hand and the box,
    not the whole 2 x 2 m floor, whose size would otherwise set the extent (0.78)."""
    centre = obj_to_world(hand_pos, CUBOID_VIEW_CENTRE_OBJ)
    return f"""  <!-- Default view: hand and box (the floor plane alone would set a 0.78 m extent). -->
  <statistic center="{fmt(centre)}" extent="{CUBOID_VIEW_EXTENT}"/>
"""


def object_pairs_cylinder(hand_pos, n_samples: int = N_SAMPLES):
    """Cylinder vs the hand geoms that can reach it over the thesis placement range."""

    geoms = ["palm"] + [g for f in FINGERS for g in link_geoms(f)]
    candidates = [(g, "cylinder") for g in geoms]
    xml = hand_scene_xml("probe", hand_pos, 0.0, [], [], cylinder_world(hand_pos))

    def set_object(m, d, rng):
        p = (rng.uniform(*CYL_RANGE_X), rng.uniform(*CYL_RANGE_Y), CYL_CENTRE_OBJ[2])
        d.mocap_pos[0] = obj_to_world(hand_pos, p)

    close = _sample_close_pairs(xml, candidates, n_samples, seed=1, set_object=set_object)
    return [(a, b, (MU_TIP if a.endswith("_tip") else MU_LINK) * MU_OBJECT) for a, b in close]


def object_pairs_cuboid():
    """The free cuboid can meet every hand geom except the three finger metacarpal stubs
    (they sit behind the palm face, x < 0.0111) and the floor."""
    stubs = {f"{f}_metacarpal" for f in ("index", "middle", "small")}
    geoms = ["palm"] + [g for f in FINGERS for g in link_geoms(f) if g not in stubs]
    pairs = [(g, "cuboid", (MU_TIP if g.endswith("_tip") else MU_LINK) * MU_OBJECT) for g in geoms]
    pairs.append(("floor", "cuboid", MU_GROUND * MU_OBJECT))
    return pairs


def build_all(n_samples: int = N_SAMPLES) -> dict[str, str]:
    """All model files as {file name: XML text}."""
    hp = hand_pairs(n_samples)
    out = {
        # the bare hand with the palm frame (= URDF base_link) as the world frame
        "allegro_right.xml": hand_scene_xml("allegro_right", (0.0, 0.0, 0.0), 0.0, hp, [], "",
                                            hand_quat=(1.0, 0.0, 0.0, 0.0)),
        "finger.xml": hand_scene_xml("allegro_finger", HAND_POS["finger"], -9.81, hp, [], ""),
    }
    cyl = HAND_POS["cylinder"]
    out["cylinder.xml"] = hand_scene_xml("allegro_cylinder", cyl, 0.0, hp,
                                         object_pairs_cylinder(cyl, n_samples), cylinder_world(cyl),
                                         max_contacts=MAX_CONTACTS["cylinder"])
    cub = HAND_POS["cuboid"]
    out["cuboid.xml"] = hand_scene_xml("allegro_cuboid", cub, -9.81, hp, object_pairs_cuboid(),
                                       cuboid_world(cub), max_contacts=MAX_CONTACTS["cuboid"],
                                       top_extra=cuboid_statistic(cub))
    return out


def main(argv) -> int:
    files = build_all()
    if "--check" in argv:
        stale = [n for n, text in files.items() if (HERE / n).read_text() != text]
        print("stale:", stale if stale else "none")
        return 1 if stale else 0
    for name, text in files.items():
        (HERE / name).write_text(text)
        print("wrote", HERE / name)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
