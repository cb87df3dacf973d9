#!/usr/bin/env python
"""Time one GPS iteration (and the per-iteration evaluation) on a task.

    python scripts/bench_gps.py --task finger --conditions 4 --samples 30 [--json out.json]
    python scripts/bench_gps.py --task finger --phases

Compile time is reported separately; steady-state times are the mean of --repeat
iterations after the first, each ended with block_until_ready: the two-program loop
(``gps_iteration``, then ``evaluate``), and beside it the training loop's default, the
same iteration and evaluation as one program whose samples and evaluation rollouts are
one batch (``gps_iteration_evaluating``).

--phases times each phase of one iteration as its own compiled program, fed with the
previous phase's outputs (after --warm-iterations real iterations, default 1, so buffers
and priors hold data):
sampling, cost expansion, dynamics prior + fit, policy linearisation (with its prior
update), step size, C-step, S-step, relinearisation + dual update, the evaluation
rollout, then the host side of the training loop: metrics transfer, metrics line +
checkpoint + best/ + plot (``experiment.record_iteration``) and, inside it, the
checkpoint and the plot alone. Beside each time: its compile seconds (traced, lowered and
compiled ahead of time, before its first run) and the sequential
device work it contains (what bounds it from below however wide the device). Phases
compiled apart lose the fusion across phase boundaries, so their sum is compared with
the whole iteration's time."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import Heartbeat, OneLineParser, new_file_problem, positive_int  # noqa: E402


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="finger")
    parser.add_argument("--conditions", type=positive_int, nargs="+", default=[4])
    parser.add_argument("--samples", type=positive_int, default=30)
    parser.add_argument("--horizon", type=positive_int)
    parser.add_argument("--policy-steps", type=positive_int)
    parser.add_argument("--test-conditions", type=positive_int, default=100)
    parser.add_argument("--repeat", type=positive_int, default=3)
    parser.add_argument("--phases", action="store_true", help="time each phase of the iteration apart")
    parser.add_argument("--warm-iterations", type=positive_int, default=None, metavar="K",
                        help="with --phases: run K whole iterations before timing the phases (default 1; "
                             "the priors' buffers fill in the first few, and while they fill the mixtures "
                             "are reseeded with k-means every iteration)")
    parser.add_argument("--settle-once", action=argparse.BooleanOptionalAction, default=True,
                        help="start the rollouts from initial states simulated once, as train.py does "
                             "(--no-settle-once: every rollout program resets its conditions; default: on)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a GPSConfig field, as train.py does (e.g. --set eta_candidates=8)")
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    from gpsjax.run import experiment, run_config

    import tasks

    if args.warm_iterations is not None and not args.phases:
        parser.fail("--warm-iterations sets the state --phases times its phases from; give --phases too")
    args.warm_iterations = args.warm_iterations or 1
    problem = new_file_problem("--json", args.json)  # before minutes of compiling, not after
    if problem:
        parser.fail(problem)
    try:
        args.overrides = run_config.parse_overrides(args.set)
        task = run_config.resolve_task(args.task, tasks.get)  # an unknown name fails here, in one line
        for n in args.conditions:  # each config's values checked before the first compile
            run_config.make_config(task, _overrides(args, n), "task")
    except run_config.RunError as error:
        parser.fail(str(error))
    if args.phases:
        return phases_main(args)

    import jax

    import tasks
    from gpsjax.iteration.gps import evaluate, gps_iteration, gps_iteration_evaluating

    device = jax.devices()[0].device_kind
    rows = []
    for n in args.conditions:
        overrides = _overrides(args, n)
        run = experiment.build_run("/nonexistent", tasks.get(args.task), 0, overrides, args.test_conditions)
        problem, tests, settle_s = _problem_and_tests(run, args.settle_once)
        state = run.state
        say(f"{args.task}, {n} conditions: gps_iteration, then evaluate, then both as one program; "
            f"each first with its compile, then {args.repeat} runs")
        with Heartbeat("gps_iteration, compile included"):
            began = time.perf_counter()
            state, metrics = jax.block_until_ready(gps_iteration(problem, state, jax.random.PRNGKey(0)))
            first = time.perf_counter() - began
        with Heartbeat("evaluate, compile included"):
            began = time.perf_counter()
            jax.block_until_ready(evaluate(problem, state, tests))
            first_eval = time.perf_counter() - began
        say(f"  first calls, compile included: gps_iteration {first:.1f} s, evaluate {first_eval:.1f} s")
        times, eval_times = [], []
        with Heartbeat(f"{args.repeat} runs of each"):
            for i in range(args.repeat):
                began = time.perf_counter()
                state, metrics = jax.block_until_ready(gps_iteration(problem, state, jax.random.PRNGKey(i + 1)))
                times.append(time.perf_counter() - began)
                began = time.perf_counter()
                jax.block_until_ready(evaluate(problem, state, tests))
                eval_times.append(time.perf_counter() - began)
        say(f"  gps_iteration {sum(times) / len(times):.3f} s, evaluate {sum(eval_times) / len(eval_times):.3f} s")
        # The same iteration and evaluation as one program sharing one rollout (issue 16).
        with Heartbeat("gps_iteration_evaluating, compile included"):
            began = time.perf_counter()
            jax.block_until_ready(gps_iteration_evaluating(problem, state, jax.random.PRNGKey(0), tests))
            fused_first = time.perf_counter() - began
        fused_times = []
        with Heartbeat(f"{args.repeat} runs of gps_iteration_evaluating"):
            for i in range(args.repeat):
                began = time.perf_counter()
                jax.block_until_ready(gps_iteration_evaluating(problem, state, jax.random.PRNGKey(i + 1), tests))
                fused_times.append(time.perf_counter() - began)
        say(f"  gps_iteration_evaluating: first {fused_first:.1f} s, then {sum(fused_times) / len(fused_times):.3f} s")
        row = {"task": args.task, "device": device, "conditions": n, "samples": args.samples,
               "T": run.config.T, "policy_steps": run.config.policy_steps,
               "first_iteration_s": first, "iteration_s": sum(times) / len(times),
               "first_evaluation_s": first_eval, "evaluation_s": sum(eval_times) / len(eval_times),
               "fused_first_s": fused_first, "fused_s": sum(fused_times) / len(fused_times),
               "settle_once": args.settle_once, "settle_s": settle_s,
               "compiles": gps_iteration._cache_size()}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| task | device | N x M | T | policy steps | 1st iteration (incl. compile) s | iteration s | "
          "evaluation s | iteration + evaluation, one rollout: 1st s | s | settled once (incl. compile) s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        settle = "no" if r["settle_s"] is None else f"{r['settle_s']:.1f}"
        print(f"| {r['task']} | {r['device']} | {r['conditions']} x {r['samples']} | {r['T']} | {r['policy_steps']} | "
              f"{r['first_iteration_s']:.1f} | {r['iteration_s']:.3f} | {r['evaluation_s']:.3f} | "
              f"{r['fused_first_s']:.1f} | {r['fused_s']:.3f} | {settle} |")
    if args.json:
        with open(args.json, "x") as handle:
            json.dump(rows, handle, indent=2)
    return 0


def _problem_and_tests(run, settle_once: bool):
    """(problem, evaluation batch, seconds of the settle or None) as the training loop
    builds them: with ``settle_once`` the conditions' initial states are simulated first,
    once (timed, compile included), and every program starts from them."""
    import jax

    from gpsjax.run import experiment

    if not settle_once:
        return (*experiment.loop_inputs(run, settle_once=False), None)
    with Heartbeat("initial states (the settle), compile included"):
        began = time.perf_counter()
        problem, tests = jax.block_until_ready(experiment.loop_inputs(run))
        seconds = time.perf_counter() - began
    say(f"  initial states simulated once: {seconds:.1f} s, compile included")
    return problem, tests, seconds


def _overrides(args, conditions: int) -> dict:
    """--set's fields, then the explicit flags that were given."""
    flags = dict(conditions=conditions, samples=args.samples, T=args.horizon, policy_steps=args.policy_steps)
    return {**args.overrides, **{k: v for k, v in flags.items() if v is not None}}


def say(text: str) -> None:
    """Progress on stderr as each piece finishes: a contact task's compiles take minutes on
    a CPU, and a silent bench cannot be told from a hung one (stdout keeps the results)."""
    print(text, file=sys.stderr, flush=True)


def compile_then_run(name: str, fn, repeat: int, *args):
    """(output, compile seconds, mean run seconds) of ``fn`` (jitted here unless it is),
    lowered and compiled ahead of time, then run once unmeasured and ``repeat`` times
    measured: each stage said as it ends and under a heartbeat while it lasts."""
    import jax

    with Heartbeat(f"{name}: compiling"):
        began = time.perf_counter()
        compiled = (fn if hasattr(fn, "lower") else jax.jit(fn)).lower(*args).compile()
        compile_seconds = time.perf_counter() - began
    say(f"  {name}: compiled in {compile_seconds:.1f} s")
    with Heartbeat(f"{name}: running"):
        out, _, mean = _timed(compiled, repeat, *args)
    say(f"  {name}: {mean:.4f} s a run (mean of {repeat})")
    return out, compile_seconds, mean


def _timed(fn, repeat: int, *args, **kwargs):
    """(output, first call seconds incl. compile, mean seconds of ``repeat`` more calls)."""
    import jax

    began = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    first = time.perf_counter() - began
    times = []
    for _ in range(repeat):
        began = time.perf_counter()
        jax.block_until_ready(fn(*args, **kwargs))
        times.append(time.perf_counter() - began)
    return out, first, sum(times) / len(times)


def time_phases(run, repeat: int, directory: str, settle_once: bool = True, warm_iterations: int = 1) -> list[dict]:
    """Rows {phase, seconds, compile_seconds, sequential} for ``run`` (see the docstring)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from gpsjax.iteration import algorithms, gps, phases
    from gpsjax.run import checkpoint, experiment, report, run_files

    config = run.config
    problem, tests, _ = _problem_and_tests(run, settle_once)
    # One real iteration first: the priors' buffers, the previous iteration and the policy
    # then hold what they hold in a run, so each phase does its real work.
    say("the whole iteration first (one program), for the state every phase starts from...")
    with Heartbeat("whole iteration: compiling"):
        began = time.perf_counter()
        whole_program = gps.gps_iteration.lower(problem, run.state, jax.random.PRNGKey(0)).compile()
        whole_compile = time.perf_counter() - began
    say(f"  whole iteration: compiled in {whole_compile:.1f} s")
    state = run.state
    for warm in range(warm_iterations):
        with Heartbeat(f"whole iteration {warm + 1} of {warm_iterations}: running"):
            state, _ = jax.block_until_ready(whole_program(problem, state, jax.random.PRNGKey(warm)))
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    rows = []

    def phase(name, fn, *args, sequential=""):
        say(f"{name}:")
        out, compile_seconds, mean = compile_then_run(name, fn, repeat, *args)
        rows.append({"phase": name, "seconds": mean, "compile_seconds": compile_seconds, "sequential": sequential})
        return out

    T = config.T
    if config.policy_samples:
        # The policy's own rollouts share the sampling batch and go to the S-step only.
        samples, policy_samples, _ = phase("sampling (N x (M + Mp) rollouts)",
                                           phases.sample_and_evaluate, problem, state, keys[0],
                                           sequential=f"{T} control steps")
        training_samples = phases.training_samples(samples, policy_samples)
    else:
        samples = phase("sampling (N x M rollouts)", phases.sample, problem, config, state.controllers, keys[0],
                        sequential=f"{T} control steps")
        training_samples = samples
    cost = phase("cost expansion", phases.expand_cost, problem, samples, sequential="autodiff per step, vmapped")[2]
    _, dynamics, _, _ = phase("dynamics prior (EM) + fit", phases.fit_dynamics, config, state.dynamics_prior, samples,
                              keys[1], sequential=f"{config.em_iterations} EM iterations")
    linearization = phase("policy linearisation + its prior", lambda *a: phases.linearize_policy(*a, key=keys[2]),
                          problem, config, state.policy, state.policy_prior, samples,
                          sequential=f"{config.em_iterations} EM iterations")
    badmm = config.algorithm == "badmm"
    anchor = algorithms.ALGORITHMS[config.algorithm].anchor(state, linearization)
    step_mult = phase("step size", phases.adapt_step_size, config, state.previous, state.controllers, anchor,
                      dynamics, cost, state.step_mult, sequential=f"3 x {T}-step forward passes")
    extra = dict(nu=state.nu, policy=linearization.controller, lagrange=state.lagrange) if badmm else {}
    c_step = phase("C-step (dual search)", lambda *a: phases.c_step(*a, **extra), config, cost, dynamics, anchor,
                   step_mult, state.eta)
    passes = np.asarray(c_step.search.iterations)
    per_round = "" if config.eta_candidates == 1 else f" (each {config.eta_candidates} eta values at once)"
    rows[-1]["sequential"] = (f"{passes.max()} (mean {passes.mean():.1f}) backward + forward passes of "
                              f"{T} steps{per_round}")
    nu = state.nu if badmm else jnp.ones_like(state.nu)
    lagrange = state.lagrange if badmm else jnp.zeros_like(state.lagrange)
    s_step = phase("S-step (policy training)", phases.s_step, problem, config, state.policy, c_step.controllers,
                   training_samples, nu, lagrange, keys[3], sequential=f"{config.policy_steps} Adam steps")

    def relinearise_and_dual(problem, config, policy, prior, samples, controllers, dynamics, nu, lagrange):
        policy_controller = phases.linearize_policy(problem, config, policy, prior, samples).controller
        policy_kl, gap = phases.policy_divergence(controllers, policy_controller, dynamics)
        return phases.dual_update(config, policy_kl, gap, nu, lagrange)

    phase("relinearisation + dual update", relinearise_and_dual, problem, config, s_step.policy,
          linearization.prior, samples, c_step.controllers, dynamics, nu, lagrange,
          sequential=f"one {T}-step forward pass")
    evaluation = phase("evaluation (2N + P rollouts)", gps.evaluate, problem, state, tests,
                       sequential=f"{T} control steps")
    with Heartbeat("whole iteration: running"):
        whole, _, mean = _timed(whole_program, repeat, problem, state, jax.random.PRNGKey(2))
    say(f"  whole iteration: {mean:.4f} s a run (mean of {repeat})")
    rows.append({"phase": "whole iteration (one program)", "seconds": mean, "compile_seconds": whole_compile,
                 "sequential": ""})

    # The host side of the loop, as experiment.iterate does it.
    metrics = whole[1]
    began = time.perf_counter()
    for _ in range(repeat):
        row = {k: v for k, v in jax.device_get(metrics).items()}
    rows.append({"phase": "metrics transfer", "seconds": (time.perf_counter() - began) / repeat,
                 "compile_seconds": 0.0, "sequential": ""})
    run.directory = directory
    run_files.prepare_directory(run, resume=False)
    num_validation = int(run.validation_conditions.shape[0])
    row = {"iteration": 0, **{k: experiment.to_plain(v) for k, v in row.items() if k != "iteration"},
           **experiment.evaluation_summary(run.task, evaluation, num_validation), "seconds": 0.0}
    best, times, saves, plots = np.inf, [], [], []
    for i in range(repeat):
        began = time.perf_counter()
        best = experiment.record_iteration(run, i, state, dict(row, iteration=i), best)
        times.append(time.perf_counter() - began)
        began = time.perf_counter()
        checkpoint.save(os.path.join(directory, "bench-checkpoints"), i + 1, state)
        saves.append(time.perf_counter() - began)
        began = time.perf_counter()
        report.plot_learning_curve(directory, run.task)
        plots.append(time.perf_counter() - began)
    for name, values in (("files: metrics line + checkpoint + best/ + plot", times), ("  of which checkpoint", saves),
                         ("  of which plot", plots)):
        rows.append({"phase": name, "seconds": sum(values) / len(values), "compile_seconds": 0.0, "sequential": ""})
    return rows


def phases_main(args) -> int:
    import tempfile

    import jax

    import tasks
    from gpsjax.run import experiment

    device = jax.devices()[0].device_kind
    all_rows = []
    for n in args.conditions:
        overrides = _overrides(args, n)
        run = experiment.build_run("/nonexistent", tasks.get(args.task), 0, overrides, args.test_conditions,
                                   validation_conditions=20)
        with tempfile.TemporaryDirectory() as directory:
            rows = time_phases(run, args.repeat, os.path.join(directory, "run"), args.settle_once,
                               args.warm_iterations)
        head = (f"{args.task}, {device}, N x M = {n} x {args.samples}, T = {run.config.T}, "
                f"{run.config.algorithm}, policy steps {run.config.policy_steps}, mean of {args.repeat}, "
                f"after {args.warm_iterations} whole iteration(s)"
                + "".join(f", {k} = {v}" for k, v in args.overrides.items()))
        print(f"\n{head}\n\n| phase | s | compile s | sequential work |\n|---|---|---|---|")
        device_phases = [r for r in rows if not r["phase"].startswith(("whole", "metrics", "files", "  "))]
        for r in rows:
            print(f"| {r['phase']} | {r['seconds']:.4f} | {r['compile_seconds']:.1f} | {r['sequential']} |")
        print(f"| sum of the device phases above | {sum(r['seconds'] for r in device_phases):.4f} | | |")
        for r in rows:
            r.update(task=args.task, device=device, conditions=n, samples=args.samples, T=run.config.T,
                     warm_iterations=args.warm_iterations,
                     policy_steps=run.config.policy_steps, algorithm=run.config.algorithm)
        all_rows += rows
    if args.json:
        with open(args.json, "x") as handle:
            json.dump(all_rows, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
