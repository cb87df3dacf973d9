#!/usr/bin/env python
"""Plot what the fingertips feel in one rollout of a cylinder run: python scripts/plot_touch.py RUN_DIR

A taxel sanity check a person can read (issue: cylinder rolling): on one fresh unseen
condition, the summed taxel readings of the thumb and index tips through the settle (the
weak servo closing the fingers on the cylinder, read after every control step) and then
through the global policy's mean-action rollout, above the cylinder angle with the two
targets (+-180 deg). Contact should appear during the settle and, where the policy keeps
rolling, stay on. Writes RUN_DIR/touch.png (never replaced unless --overwrite) and prints
per tip the first settle step in contact and the share of control steps in contact.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import (OneLineParser, add_compile_cache_argument, non_negative_int,  # noqa: E402
                         run_directory, run_task_name, trace_cache_default)

TIPS = ("thumb", "index")  # the first two tips of hand.TIP_GEOMS, the ones the policy reads
CONTACT = 1e-3  # N summed over a tip's taxels: "in contact" for the printed summary


def touch_trace(run, condition, program=None):
    """{settle [S, 2], taxels [T, 2] (summed per tip: N), angle [T] (rad)} for one
    condition [dC]: settle rows after each settle step (the last one is the reset state),
    then the states of the policy's noise-free rollout, x_0 (the reset) to x_{T-1}, whose
    last angle is the one the run's metrics call final.

    The rollout is row 0 of the evaluation batch of the training loop's own program
    (``program``, default ``gps_iteration_evaluating``: its unseen and validation
    conditions, the first replaced by ``condition``), so the program a default training
    compiled, which the compile cache then holds, serves here too: one iteration's work
    instead of a compile of its own (minutes for the cylinder on a CPU). Only the settle is
    a program of its own."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from gpsjax.allegro import tactile
    from gpsjax.iteration.gps import gps_iteration_evaluating
    from tasks import cylinder

    mj_model, _ = cylinder._model()
    from gpsjax.run.experiment import evaluation_conditions, settled

    program = gps_iteration_evaluating if program is None else program
    tests = np.array(evaluation_conditions(run))  # a copy: row 0 becomes the fresh condition
    tests[0] = condition
    # As the training loop passes them (its initial states settled once), so that its program serves.
    problem, starts = settled(run.problem, jnp.asarray(tests))
    # The evaluation is noise-free: the key only draws the iteration's samples, unused here.
    _, _, evaluation = program(problem, run.state, jax.random.PRNGKey(0), starts)
    policy_rows = evaluation["policy_test"]
    settle = jax.jit(cylinder.settle_taxels_fn(mj_model))(run.problem.env.params, jnp.asarray(condition))
    X, O, settle = (np.asarray(a) for a in jax.device_get((policy_rows.X[0, 0], policy_rows.O[0, 0], settle)))
    if not bool(policy_rows.valid[0, 0]):  # the evaluation zeroes a rollout that went non-finite: say so
        X, O = np.full_like(X, np.nan), np.full_like(O, np.nan)
    n = len(TIPS) * tactile.TAXELS_PER_TIP

    def per_tip(taxels):
        return taxels[..., :n].reshape(taxels.shape[:-1] + (len(TIPS), -1)).sum(-1)

    return {"settle": per_tip(settle), "taxels": per_tip(O[:, cylinder.OBS_TAXELS]), "angle": X[:, cylinder.ANGLE]}


def touch_figure(trace, dt: float, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    settle, taxels, angle = (np.asarray(trace[k]) for k in ("settle", "taxels", "angle"))
    S, T1 = settle.shape[0], taxels.shape[0]
    t_settle = dt * (np.arange(S) + 1 - S)  # the last settle row is the reset state at t = 0
    t = dt * np.arange(T1)
    figure, (touch, turn) = plt.subplots(2, 1, figsize=(7, 5), sharex=True, constrained_layout=True)
    for tip, colour in zip(range(len(TIPS)), ("tab:blue", "tab:orange")):
        touch.plot(np.concatenate([t_settle, t[1:]]), np.concatenate([settle[:, tip], taxels[1:, tip]]),
                   color=colour, label=f"{TIPS[tip]} tip")
    for axis in (touch, turn):
        axis.axvspan(t_settle[0] - dt, 0.0, color="0.9", zorder=0)
    touch.text(t_settle[0] - dt, touch.get_ylim()[1], " settle (servo)", va="top", fontsize=8)
    touch.set_ylabel("summed taxels (N)")
    touch.legend(loc="upper right", fontsize=8)
    turn.plot(t, np.degrees(angle), color="k", label="cylinder angle")
    for target in (180.0, -180.0):
        turn.axhline(target, color="tab:green", linestyle="--", linewidth=1)
    turn.set_ylabel("cylinder angle (deg)")
    turn.set_xlabel("time (s); torque control from 0")
    touch.set_title(title, fontsize=9)
    return figure


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=run_directory)
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of the fresh unseen condition")
    parser.add_argument("--best", action="store_true",
                        help="the best validation iteration's policy (best/) instead of the last")
    parser.add_argument("--output", help="PNG path (default RUN_DIR/touch.png)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    add_compile_cache_argument(parser)
    args = parser.parse_args(argv)
    output = args.output or os.path.join(args.run_dir, "touch.png")
    if not output.lower().endswith(".png"):
        parser.fail(f"--output {output!r} must end in .png")
    if not os.path.isdir(os.path.dirname(os.path.abspath(output))):
        parser.fail(f"the directory of --output {output!r} does not exist")
    if os.path.exists(output) and not args.overwrite:
        parser.fail(f"{output} already exists; pass --overwrite to replace it or choose another --output")

    import numpy as np

    import tasks
    from gpsjax.run import checkpoint, experiment, run_config
    from tasks import cylinder

    try:
        cache_directory = experiment.enable_compile_cache(args.compile_cache)
    except run_config.RunError as error:
        parser.fail(str(error))
    try:
        task_name = run_task_name(args.run_dir)
        if task_name != "cylinder":
            raise run_config.RunError(f"{args.run_dir} is a {task_name!r} run; the touch plot is "
                                      f"for cylinder runs")
        run = experiment.load_run(args.run_dir, tasks.get, best=args.best)
    except (run_config.RunError, checkpoint.CheckpointError, ValueError) as error:
        parser.fail(str(error))

    condition = run.task.fresh_conditions(args.seed, 1)[0]
    iteration = int(run.state.iteration)
    print(f"cylinder run {args.run_dir} after {iteration} iterations{' (best/)' if args.best else ''}: "
          f"settle and policy rollout on one fresh unseen condition (seed {args.seed})", flush=True)
    from gpsjax.mjx.model import MODELS_DIR

    # The program as train.py wraps it, so a traced form it stored is read back here too.
    traced = experiment.make_trace_cache(cache_directory, [MODELS_DIR]) if trace_cache_default() else None
    trace = touch_trace(run, condition, experiment.training_programs(traced).iteration_evaluating)
    dt = float(run.problem.env.params.opt.timestep) * cylinder.SUBSTEPS
    if not all(np.isfinite(np.asarray(v)).all() for v in trace.values()):
        parser.fail("the rollout went non-finite; nothing plotted")
    final = float(np.degrees(trace["angle"][-1]))
    for tip, name in enumerate(TIPS):
        touching = np.flatnonzero(trace["settle"][:, tip] > CONTACT)
        first = f"from settle step {touching[0] + 1} of {trace['settle'].shape[0]}" if touching.size else \
            "not during the settle"
        share = float((trace["taxels"][1:, tip] > CONTACT).mean())
        print(f"  {name} tip: in contact {first}; in {100 * share:.0f} % of the {trace['taxels'].shape[0] - 1} "
              f"control steps")
    print(f"  cylinder angle after {trace['angle'].shape[0] - 1} steps: {final:.1f} deg")
    figure = touch_figure(trace, dt, f"{args.run_dir}, iteration {iteration}, fresh unseen condition "
                                     f"(seed {args.seed}): final angle {final:.1f} deg")
    figure.savefig(output, dpi=120)
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
