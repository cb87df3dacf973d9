"""load_model's and make_environment's inputs: a bad one is a one-line ValueError naming
it, raised by the call that got it, and unlimited actuators stay unlimited on both of
make_environment's action paths (with and without action_to_ctrl). One slide joint, so
nothing here compiles an MJX step except the one comparison with MuJoCo C's mj_step."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gpsjax.mjx import model, sim

SLIDE = """<mujoco><option timestep="0.01"><flag contact="disable" gravity="disable"/></option>
<worldbody><body name="b"><joint name="s" type="slide" axis="1 0 0" damping="0.1"/>
<geom type="sphere" size="0.05" mass="1"/></body></worldbody>
<actuator><motor joint="s" RANGE/></actuator></mujoco>"""


def _slide(ctrl='ctrlrange="-1 1"'):
    return SLIDE.replace("RANGE", ctrl)


def _one_line_error(call, match):
    with pytest.raises(ValueError, match=match) as error:
        call()
    assert "\n" not in str(error.value)
    return str(error.value)


# --------------------------------------------------------------------------- item 2
def test_action_to_ctrl_clips_like_the_default_path():
    """With an identity action_to_ctrl, clip_action agrees with the default path (u is
    ctrl): the actuator's ctrlrange, and for an unlimited actuator no clip at all."""
    for ctrl, bounds in (('ctrlrange="-1 1"', (-1.0, 1.0)),
                         ('ctrlrange="-3 0.5"', (-3.0, 0.5)),         # asymmetric: was clipped to +-0.5
                         ('ctrllimited="false"', (-np.inf, np.inf)),  # unlimited: was clipped to [0, 0]
                         ("", (-np.inf, np.inf))):                    # no ctrlrange at all: unlimited too
        mj_model, mjx_model = model.load_model(_slide(ctrl))
        plain = sim.make_environment(mj_model, mjx_model, substeps=1)
        mapped = sim.make_environment(mj_model, mjx_model, substeps=1, action_to_ctrl=lambda p, s, u: u, dU=1)
        for u in (-7.0, -0.4, 0.3, 7.0):
            want = np.clip(u, *bounds)
            np.testing.assert_allclose(plain.clip_action(jnp.array([u])), [want], err_msg=ctrl)
            np.testing.assert_allclose(mapped.clip_action(jnp.array([u])), [want], err_msg=ctrl)
        assert model.torque_limit(mj_model) == max(-bounds[0], bounds[1]), ctrl


def test_two_actuators_one_unlimited_leave_a_mapped_action_unclipped():
    """action_to_ctrl may send any entry to the unlimited motor: no entry is clipped."""
    two = SLIDE.replace("<motor joint=\"s\" RANGE/>", '<motor joint="s" ctrlrange="-1 1"/><motor joint="s"/>')
    env = sim.make_environment(*model.load_model(two), substeps=1, action_to_ctrl=lambda p, s, u: u, dU=2)
    np.testing.assert_allclose(env.clip_action(jnp.array([-5.0, 5.0])), [-5.0, 5.0])


@pytest.mark.slow
def test_unlimited_plant_driven_through_action_to_ctrl_moves_as_mujoco_c_says():
    """The probe's case: no ctrlrange, ctrl = 2 u. The clipped action drives the plant as
    MuJoCo C's mj_step does with ctrl 1 (it used to be clipped to 0: a frozen plant)."""
    mj_model, mjx_model = model.load_model(_slide(""))
    env = sim.make_environment(mj_model, mjx_model, substeps=3, action_to_ctrl=lambda p, s, u: 2 * u, dU=1)
    u = env.clip_action(jnp.array([0.5]))
    x = env.state(env.params, env.step(env.params, env.reset(env.params, jnp.zeros(1)), u))
    data = mujoco.MjData(mj_model)
    data.ctrl[:] = 1.0
    for _ in range(3):
        mujoco.mj_step(mj_model, data)
    assert data.qvel[0] > 0.02  # the step does move it
    np.testing.assert_allclose(x, np.concatenate([data.qpos, data.qvel]), rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------- item 5
@pytest.mark.parametrize("arguments, match", [
    (dict(substeps=0), r"^make_environment: substeps must be a positive int, got 0$"),
    (dict(substeps=-3), r"^make_environment: substeps must be a positive int, got -3$"),
    (dict(substeps=2.5), r"^make_environment: substeps must be a positive int, got 2\.5$"),
    (dict(substeps=True), r"^make_environment: substeps must be a positive int, got True$"),
    (dict(unroll_substeps=0), r"^make_environment: unroll_substeps must be a positive int, got 0$"),
    (dict(action_to_ctrl=lambda p, s, u: u, dU=0), r"^make_environment: dU must be a positive int, got 0$"),
    (dict(action_to_ctrl=lambda p, s, u: u, dU=1.5), r"^make_environment: dU must be a positive int, got 1\.5$"),
    (dict(dU=2), r"^make_environment: without action_to_ctrl .* dU is the model's 1 actuators .*got 2$"),
    (dict(state=3), r"^make_environment: state must be a function or None, got 3$"),
])
def test_make_environment_refuses_bad_numbers(arguments, match):
    mj_model, mjx_model = model.load_model(_slide())
    _one_line_error(lambda: sim.make_environment(mj_model, mjx_model, **{"substeps": 1, **arguments}), match)


# --------------------------------------------------------------------------- item 13
def test_a_model_without_degrees_of_freedom_is_refused_by_make_environment():
    """A site actuator on a welded body: nu = 1 but nv = 0, which MJX cannot scan."""
    welded = ("<mujoco><worldbody><body><geom size='0.1' mass='1'/><site name='p'/></body></worldbody>"
              "<actuator><motor site='p' gear='1 0 0 0 0 0'/></actuator></mujoco>")
    mj_model, mjx_model = model.load_model(welded)
    assert (mj_model.nu, mj_model.nv) == (1, 0)
    _one_line_error(lambda: sim.make_environment(mj_model, mjx_model), r"^make_environment: the model has no degrees "
                    r"of freedom \(no joints\)")


# --------------------------------------------------------------------------- item 10
@pytest.mark.parametrize("options, match", [
    (dict(solver="Newton"), r"^solver must be one of \('newton', 'cg'\), got 'Newton'$"),
    (dict(cone="round"), r"^cone must be one of \('pyramidal', 'elliptic'\), got 'round'$"),
    (dict(integrator="RK4"), r"^integrator must be one of \('euler', 'implicitfast'\), got 'RK4'$"),
    (dict(timestep=-1.0), r"^timestep must be a positive finite number, got -1\.0$"),
    (dict(timestep=0), r"^timestep must be a positive finite number, got 0$"),
    (dict(timestep=float("nan")), r"^timestep must be a positive finite number, got nan$"),
    (dict(torque_limit="1"), r"^torque_limit must be a positive finite number, got '1'$"),
    (dict(iterations=0), r"^iterations must be a positive int, got 0$"),
    (dict(ls_iterations=2.5), r"^ls_iterations must be a positive int, got 2\.5$"),
    (dict(max_contact_points=-2), r"^max_contact_points \(or -1: no cap\) must be a positive int, got -2$"),
    (dict(max_geom_pairs=0), r"^max_geom_pairs \(or -1: no cap\) must be a positive int, got 0$"),
    (dict(eulerdamp="yes"), r"^eulerdamp must be True, False or None, got 'yes'$"),
    (dict(joints=("s",), damping=[1.0, 2.0]),
     r"^damping must be a scalar or one value per joints entry \(1\), got shape \(2,\)$"),
    (dict(joints=("s",), armature=[[0.1]]), r"^armature must be a scalar or one value per joints entry"),
    (dict(joints=("s",), armature=-0.1), r"^armature must be finite and non-negative, got -0\.1$"),
    (dict(joints=("s",), damping=float("inf")), r"^damping must be finite and non-negative, got inf$"),
    (dict(joints=("s",), damping="a lot"), r"^damping must be a number or one number per joints entry"),
    (dict(damping=1.0), r"^damping is given but joints is empty"),
    (dict(joints=("sx",), damping=1.0), r"^joints: MJCF string has no joint named 'sx' \(its named joints: 's'\)$"),
    (dict(joints="s", damping=1.0), r"^joints must be a sequence of joint names, not the string 's'$"),
])
def test_load_model_refuses_bad_options(options, match):
    _one_line_error(lambda: model.load_model(_slide(), **options), match)



def test_minus_one_lifts_a_contact_cap_the_file_sets():
    # -1 is MJX's "no cap" (its value where a file sets none): the one way to lift a cap.
    capped = _slide().replace("<mujoco>", '<mujoco><custom><numeric name="max_contact_points" data="4"/></custom>', 1)
    numeric = lambda m: m.numeric_data[m.numeric_adr[0]] if m.nnumeric else None
    assert numeric(model.load_model(capped)[0]) == 4
    assert numeric(model.load_model(capped, max_contact_points=-1)[0]) == -1
