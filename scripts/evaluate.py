#!/usr/bin/env python
"""Evaluate a trained run's global policy on fresh unseen conditions:
python scripts/evaluate.py RUN_DIR --conditions 100 --seed S

Three rows, from two sets of conditions: "local controllers" and "global policy, seen"
roll out on the run's own training conditions (the local controllers exist only for
those), "global policy, unseen" on --conditions fresh ones drawn with --seed from a
stream that training, its per-iteration test set and its validation set never use. Each
row names its conditions, so the fixed training rows are not read as fresh results.

--per-condition FILE.csv also writes one row per rollout of the table: which rollouts
(``rollouts``: local = a training condition's local controller, policy_seen = the policy
on a training condition, policy_unseen = the policy on a fresh condition), the
condition's index among those, its values as the task samples them (``c0``, ``c1``, ...:
e.g. the cuboid's 16 joint angles, box position and roll / pitch / yaw), its cost,
whether it diverged, and each task metric: to see which starts the policy fails on, and
which training condition a run has not learned.

--json FILE.json writes the table itself to a new file, to be read by a program rather
than a person: the run, which policy, both sets of conditions and, for each row, its
conditions, mean cost, mean of each task metric, diverged rollouts and the median of the
headline metric (the numbers the table prints, unrounded).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import (Heartbeat, OneLineParser, add_compile_cache_argument, load_run_or_fail,  # noqa: E402
                         new_file_problem, non_negative_int, positive_int, run_directory,
                         write_new_csv, write_new_json)


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=run_directory)
    parser.add_argument("--conditions", type=positive_int, default=100,
                        help="fresh unseen conditions for the 'global policy, unseen' row (the other two rows "
                             "use the run's training conditions)")
    parser.add_argument("--seed", type=non_negative_int, default=1,
                        help="seed of the fresh unseen conditions (not of the training rows)")
    parser.add_argument("--best", action="store_true",
                        help="the best validation iteration's policy (best/) instead of the last")
    parser.add_argument("--checkpoint", type=positive_int, metavar="K",
                        help="the policy after K iterations (checkpoints/K; the console's iteration K) "
                             "instead of the last")
    parser.add_argument("--last-fit", action="store_true",
                        help="the S-step's last fit instead of the deployed policy, where the run keeps a "
                             "moving average of its fits (policy_average_decay > 0) or an ensemble of them "
                             "(policy_ensemble > 1)")
    parser.add_argument("--per-condition", metavar="CSV",
                        help="also write one row per rollout of the table (local and policy on each training "
                             "condition, policy on each unseen one: its values, cost, diverged, each metric) "
                             "to this new file")
    parser.add_argument("--json", metavar="JSON",
                        help="also write the table (every row's means, diverged count and headline median, "
                             "unrounded) to this new file")
    add_compile_cache_argument(parser)
    args = parser.parse_args(argv)
    for flag, path in (("--per-condition", args.per_condition), ("--json", args.json)):
        problem = new_file_problem(flag, path)
        if problem:
            parser.fail(problem)
    if args.best and args.checkpoint is not None:
        parser.fail("--best and --checkpoint each choose the policy: pass one")
    if args.per_condition is not None and args.json is not None and \
            os.path.abspath(args.per_condition) == os.path.abspath(args.json):
        parser.fail("--per-condition and --json name the same file")

    import jax
    import jax.numpy as jnp
    import numpy as np

    from gpsjax.run import experiment, report
    from gpsjax.iteration.gps import evaluate
    from gpsjax.iteration.phases import deploys_another_policy, without_deployed

    with Heartbeat("loading the run"):  # its scene and conditions are built (compiled) again
        run = load_run_or_fail(parser, args.run_dir, args.best, args.compile_cache, args.checkpoint)
    try:  # a batch no device holds is refused before it is drawn or compiled
        experiment.check_memory(run.config, run.problem.env, args.conditions, advice="use fewer --conditions")
    except experiment.RunError as error:
        parser.fail(str(error))
    # A stream no training or per-iteration test draw uses: fresh conditions.
    conditions = run.task.fresh_conditions(args.seed, args.conditions)
    state = run.state
    if args.last_fit:
        if not deploys_another_policy(state):
            parser.fail(f"{args.run_dir} keeps no moving average or ensemble of its policy "
                        "(policy_average_decay 0, policy_ensemble 0): its policy is the last fit already")
        state = without_deployed(state)
    # The evaluation compiles first: minutes for a contact task on a CPU.
    with Heartbeat(f"evaluating on {args.conditions} unseen conditions, compile included"):
        result = jax.block_until_ready(evaluate(run.problem, state, jnp.asarray(conditions)))
    summary = experiment.evaluation_summary(run.task, result)
    iteration = int(run.state.iteration)
    trained = int(run.config.conditions)
    if state.policy_average is not None:
        which = f"the moving average of its fits (decay {run.config.policy_average_decay:g})"
    elif state.policy_ensemble is not None:
        which = f"the mean action of its last {run.config.policy_ensemble} fits (an ensemble)"
    else:
        which = "the S-step's last fit"
    print(f"{run.task.name} run {args.run_dir} after {iteration} iterations; global policy: {which}")
    print(f"  seen: the run's {trained} training conditions (its seed {run.seed}; fixed by the run, "
          f"--conditions and --seed do not change them)")
    print(f"  unseen: {args.conditions} fresh unseen conditions (--seed {args.seed}), never trained on")
    metrics = sorted({k.split("_", 2)[-1] for k in summary if k.startswith("policy_test_")} - {"cost", "invalid"})
    sources = {"local": f"{trained} seen", "policy_train": f"{trained} seen",
               "policy_test": f"{args.conditions} unseen", "last_fit_train": f"{trained} seen",
               "last_fit_test": f"{args.conditions} unseen"}
    # Beside a deployed average or ensemble, the S-step's last fit on the same conditions.
    rows_shown = report.CURVES + ((("last_fit_train", "last fit, seen"), ("last_fit_test", "last fit, unseen"))
                                  if "last_fit_test_cost" in summary else ())
    # The means, the rollouts that diverged, then the median of the headline metric: a few
    # spun cylinders or dropped boxes move the mean far from the typical rollout.
    median_name = f"median {run.task.headline}"
    header = f"{'':24s} {'conditions':>12s} {'cost':>10s}" + "".join(f" {m:>24s}" for m in metrics) \
        + f" {'diverged':>9s} {median_name:>30s}"
    print(header)
    table = {}
    for key, label in rows_shown:
        line = f"{label:24s} {sources[key]:>12s} {summary[f'{key}_cost']:10.4g}"
        line += "".join(f" {summary[f'{key}_{m}']:24.4g}" for m in metrics)
        median = np.median(experiment.rollout_metrics(run.task, result[key])[run.task.headline])
        print(line + f" {summary[f'{key}_invalid']:9d} {median:30.4g}")
        table[key] = {"label": label, "conditions": sources[key], "cost": float(summary[f"{key}_cost"]),
                      **{m: float(summary[f"{key}_{m}"]) for m in metrics},
                      "diverged": int(summary[f"{key}_invalid"]), f"median_{run.task.headline}": float(median)}
    if args.json:
        write_new_json(args.json, {
            "task": run.task.name, "run": os.path.abspath(args.run_dir), "iteration": iteration,
            "best": bool(args.best), "policy": which, "seed": int(run.seed), "training_conditions": trained,
            "unseen_conditions": args.conditions, "unseen_seed": args.seed, "headline": run.task.headline,
            "rows": table})
        print(f"table: {args.json}")
    if args.per_condition:
        training = np.asarray(run.problem.conditions)
        rows = []
        for label, key, values in (("local", "local", training), ("policy_seen", "policy_train", training),
                                   ("policy_unseen", "policy_test", conditions)):
            rows += [{"rollouts": label, **row}
                     for row in per_condition_rows(run.task, values, result[key], result[f"{key}_cost"])]
        write_new_csv(args.per_condition, rows)
        print(f"per-condition rows: {args.per_condition}")
    return 0


def per_condition_rows(task, conditions, samples, costs) -> list[dict]:
    """One dict per condition: index, its values c0.., cost, diverged (0 / 1) and the
    task's metrics of that condition's noise-free rollout (samples: [P, 1, T, ...])."""
    import jax
    import numpy as np

    from gpsjax.run.experiment import rollout_metrics

    samples = jax.device_get(samples)
    metrics = rollout_metrics(task, samples)
    valid = np.asarray(samples.valid).reshape(len(conditions), -1).all(axis=1)
    costs = np.asarray(costs)
    rows = []
    for i, values in enumerate(np.asarray(conditions)):
        row = {"condition": i, **{f"c{j}": float(v) for j, v in enumerate(values)}}
        row.update(cost=float(costs[i]), diverged=int(not valid[i]))
        row.update({name: float(v[i]) for name, v in metrics.items()})
        rows.append(row)
    return rows


if __name__ == "__main__":
    sys.exit(main())
