#!/usr/bin/env python
"""Train GPS on a thesis task: python scripts/train.py --task finger

Writes metrics, a learning-curve plot, the config and a checkpoint per iteration to
--output (default runs/<task>-seed<seed>); --resume continues from the last checkpoint
and, with the same seed, reproduces an uninterrupted run.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import (Heartbeat, OneLineParser, add_compile_cache_argument, non_negative_int, seed_int,  # noqa: E402
                         positive_float, positive_int, set_deterministic_gpu_ops, trace_cache_default)

# --deterministic's default. XLA's deterministic GPU ops make two runs with one seed on one
# GPU, and a run killed and resumed, give the same numbers (H200, finger, 2026-12-19: every
# metric and all 120 checkpoint leaves), but cost 63 % per iteration there (3.38 against
# 2.08 s; docs/reliability.md), so off by default. The one place to change.
DETERMINISTIC_DEFAULT = False
INTERRUPTED = 130  # the shell's status for a death by SIGINT (128 + 2)


# Which flag sets which field, to name it when it disagrees with --set or a stored run.
FLAGS = {"iterations": "--iterations", "conditions": "--conditions", "samples": "--samples",
         "algorithm": "--algorithm", "T": "--horizon", "policy_steps": "--policy-steps", "kl_step": "--kl-step",
         "task": "--task", "seed": "--seed", "test_conditions": "--test-conditions",
         "validation_conditions": "--validation-conditions"}


def main(argv=None) -> int:
    """Ctrl-C ends a run between iterations' file work (experiment.interrupts_deferred)
    with one line and exit status 130; every finished iteration is kept for --resume."""
    where = {}
    try:
        return _main(argv, where)
    except KeyboardInterrupt:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()
        output = where.get("output")
        if output is None or not os.path.exists(os.path.join(output, "run.json")):
            kept = "; nothing was kept" if where.get("discarded") else ""
            print(f"interrupted before the first iteration finished{kept}", file=sys.stderr, flush=True)
            return INTERRUPTED
        from gpsjax.run import checkpoint

        done = checkpoint.latest_step(os.path.join(output, "checkpoints")) or 0
        print(f"interrupted after iteration {done}; resume with --resume --output {output}",
              file=sys.stderr, flush=True)
        return INTERRUPTED


def _main(argv, where: dict) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    import tasks  # light: a task's module (and MJX) is imported only when it is asked for

    parser.add_argument("--task", help=f"{' | '.join(tasks.names())} (default finger; cylinder-thesis is the "
                                       f"thesis code's cylinder setting, cuboid-table1 the cuboid on the thesis "
                                       f"text's Table 1 poses; a module of tasks/ is a task)")
    parser.add_argument("--iterations", type=positive_int, help="GPS iterations (task default: thesis)")
    parser.add_argument("--seed", type=seed_int, help="default 0 (0 to 2^32 - 1)")
    parser.add_argument("--conditions", type=positive_int, help="training initial conditions N")
    parser.add_argument("--samples", type=positive_int, help="rollouts per condition M")
    parser.add_argument("--algorithm", choices=("badmm", "mdgps"))
    parser.add_argument("--horizon", type=positive_int, help="control steps T (thesis: 100)")
    parser.add_argument("--start", metavar="START",
                        help="initial local controllers: task = the task's own (default), zero = the thesis' "
                             "start K = 0, k = 0 with noise init_var I, or one of the task's named starts "
                             "(finger: pd, a PD law toward the target)")
    parser.add_argument("--test-conditions", type=positive_int,
                        help="unseen conditions the policy is evaluated on every iteration (default 100)")
    parser.add_argument("--validation-conditions", type=non_negative_int,
                        help="held-out conditions that choose the best iteration's policy (saved in "
                             "best/); never trained on, disjoint from the unseen test set; 0: none (default 20)")
    parser.add_argument("--policy-steps", type=positive_int, help="Adam steps per policy update")
    parser.add_argument("--kl-step", type=positive_float, help="KL step epsilon per time step")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override any GPSConfig field, e.g. --set init_var=1e-3 (repeatable)")
    parser.add_argument("--output", help="run directory (default runs/<task>-seed<seed>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --output with its stored settings (run.json); flags given "
                             "must agree with them, except --iterations, which may extend the run")
    parser.add_argument("--keep-checkpoints", type=positive_int, metavar="N",
                        help="keep only the N newest checkpoints and best/'s, to bound a long run's disk use "
                             "(default: every iteration's); not stored in run.json: give it again with --resume")
    parser.add_argument("--no-progress", action="store_true", help="print one line per iteration instead")
    add_compile_cache_argument(parser)
    parser.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=DETERMINISTIC_DEFAULT,
                        help="deterministic GPU ops (XLA_FLAGS=--xla_gpu_deterministic_ops=true, appended to "
                             "any XLA_FLAGS given): same seed, same GPU, same numbers, resume included; "
                             "CPU runs repeat without it (default: %(default)s)")
    parser.add_argument("--one-rollout", action=argparse.BooleanOptionalAction, default=True,
                        help="one program per iteration: its samples and the previous state's evaluation "
                             "simulated as one batch (equal numbers up to float rounding, one compile fewer, one "
                             "extra iteration's work at the end; a run may be resumed with or without it; "
                             "--no-one-rollout: an iteration program and an evaluation program; default: on)")
    parser.add_argument("--settle-once", action=argparse.BooleanOptionalAction, default=True,
                        help="simulate the conditions' initial states (a contact task's settle) once before "
                             "the first iteration and start every rollout from them (equal numbers up to float "
                             "rounding; a run may be resumed with or without it; --no-settle-once: every rollout "
                             "program resets its conditions itself; default: on)")
    parser.add_argument("--trace-cache", action=argparse.BooleanOptionalAction,
                        default=trace_cache_default(),
                        help="keep the traced programs beside the compile cache (DIR/traced), so a warm start "
                             "skips tracing as well as compiling (a cuboid resume's first iteration on a 2-core CPU: "
                             "155 s -> 75 s); the same program, so the same numbers; keyed on the functions, "
                             "gpsjax's, the task's and the scenes' files and the library versions "
                             "(default: on unless GPSJAX_TRACE_CACHE=0; off with the compile cache)")
    args = parser.parse_args(argv)
    # An empty value (an unset "$TASK" in a script) is a mistake, not the default.
    for flag, value in (("--task", args.task), ("--output", args.output)):
        if value is not None and not value.strip():
            parser.fail(f"{flag} is empty" + (f"; the tasks: {', '.join(tasks.names())}" if flag == "--task" else ""))
    # Before jax is imported: XLA reads XLA_FLAGS once, when its backend starts.
    set_deterministic_gpu_ops(args.deterministic)

    from gpsjax.run import experiment  # heavy imports after argument checks
    from gpsjax.run import run_files, run_config
    from gpsjax.run.checkpoint import CheckpointError

    try:
        cache_directory = experiment.enable_compile_cache(args.compile_cache)
    except run_config.RunError as error:
        parser.fail(str(error))

    task = args.task or "finger"
    seed = 0 if args.seed is None else args.seed
    output = args.output or os.path.join("runs", f"{task}-seed{seed}")
    where["output"] = output
    flags = dict(iterations=args.iterations, conditions=args.conditions, samples=args.samples,
                 algorithm=args.algorithm, T=args.horizon, policy_steps=args.policy_steps,
                 kl_step=args.kl_step)
    try:
        overrides = run_config.merge_overrides(flags, run_config.parse_overrides(args.set), FLAGS)
        if args.resume and run_files.is_run_directory(output):
            # The stored settings, so no original flag has to be retyped.
            settings = run_files.resume_settings(output, tasks.get, args.task, args.seed, overrides,
                                                  args.test_conditions, args.validation_conditions, flags=FLAGS,
                                                  start=args.start)
        else:
            settings = run_config.RunSettings(
                task=run_config.resolve_task(task, tasks.get), seed=seed, overrides=overrides,
                test_conditions=100 if args.test_conditions is None else args.test_conditions,
                validation_conditions=20 if args.validation_conditions is None else args.validation_conditions,
                start=args.start or "task")
        run = experiment.build_run(output, **settings._asdict())
        created = not os.path.exists(output)
        # Held until this process ends: a second writer of the run is refused, naming us.
        lock = run_files.lock_directory(output)
        try:
            start = run_files.prepare_directory(run, args.resume)
        except BaseException:
            run_files.remove_if_created_and_empty(output, created)
            lock.release()
            raise
    except (run_config.RunError, CheckpointError, ValueError, MemoryError) as error:
        parser.fail(str(error) or f"out of memory while building the run ({type(error).__name__})")
    try:
        return _train(args, run, start, cache_directory, parser)
    except BaseException as error:
        # A start that failed or was stopped before its first iteration finished leaves
        # nothing behind that would refuse the corrected command.
        if start == 0 and run_files.discard_unstarted(output, created):
            where["discarded"] = True
        if isinstance(error, Exception) and _out_of_memory(error):
            parser.fail(f"out of memory for this batch ({_first_line(error)}); a run with fewer --conditions, "
                        f"--samples or --test-conditions, or a shorter --horizon, needs less")
        raise
    finally:
        lock.release()


def _out_of_memory(error: Exception) -> bool:
    return isinstance(error, MemoryError) or "RESOURCE_EXHAUSTED" in str(error)


def _first_line(error: Exception) -> str:
    text = str(error).strip().splitlines()
    return (text[0] if text else type(error).__name__)[:200]


def _train(args, run, start: int, cache_directory, parser) -> int:
    import jax
    from tqdm import tqdm

    from gpsjax.run import experiment, report, run_files

    output = run.directory

    print(f"{run.task.name}: {run.iterations} iterations, N={run.config.conditions} x M={run.config.samples}, "
          f"T={run.config.T}, {run.config.algorithm}, device {_device(args.deterministic)}; writing {output}",
          flush=True)
    if args.resume:
        # A run killed before its first checkpoint resumes from nothing: say so, rather
        # than let a fresh start pass for a continued one.
        print(f"resuming after iteration {start}, its last checkpoint" if start else
              f"--resume: {output} holds no checkpoint yet, so training starts at iteration 1", flush=True)
    headline = run.task.headline
    rows = run_files.read_metrics(output)
    if start < run.iterations:
        print(compile_notice(run.task, jax.devices()[0].platform, cache_directory), flush=True)
    # The bar starts after the first iteration, which holds the compile: its rate and ETA
    # then count training alone, and no "compiling 0%" bar is left above the first line.
    bar = None
    unit = headline_unit(headline)
    from gpsjax.mjx.model import MODELS_DIR

    traced = experiment.make_trace_cache(cache_directory, [MODELS_DIR]) if args.trace_cache else None
    cache = experiment.CompileCacheCounter().start()  # until the first row, which holds the compile
    # The first row holds the compile (minutes for a contact task), and a later iteration of
    # a contact task takes a minute on a CPU: while one runs, say how long it has been, so
    # that no iteration is silent: on a terminal the bar's elapsed time moves (or, without
    # the bar, a line redrawn in place), in a log a line comes every 10 s (a redrawn bar
    # would be a run of carriage returns there).
    def next_heartbeat(row) -> Heartbeat:
        following = row["iteration"] + 2
        what = f"iteration {following}" if following <= run.iterations else "finishing (checkpoints, best policy)"
        if bar is not None and sys.stderr.isatty():
            return Heartbeat(what, tty_every=1.0, beat=bar.refresh)
        return Heartbeat(what)

    rows_of_run = experiment.iterate(run, start, one_rollout=args.one_rollout, trace_cache=traced,
                                     keep_checkpoints=args.keep_checkpoints, settle_once=args.settle_once)
    for row in _beating(rows_of_run, Heartbeat("first iteration, compile included"), next_heartbeat):
        rows.append(row)
        cached = ""
        if cache is not None:
            cache.stop()
            said = [cache.describe(cache_directory), traced.describe() if traced else ""]
            cached, cache = f" ({'; '.join(part for part in said if part)})", None
        status = {"cost": f"{row['local_cost']:.3g}", "local": f"{row[f'local_{headline}']:.3g}{unit}",
                  "seen": f"{row[f'policy_train_{headline}']:.3g}{unit}",
                  "unseen": f"{row[f'policy_test_{headline}']:.3g}{unit}", "s": f"{row['seconds']:.1f}"}
        problems = report.problem_status(row)
        if problems:  # only when non-zero: a run that learns nothing must not look fine
            status["PROBLEMS"] = problems
        if args.no_progress:
            print(f"iteration {row['iteration'] + 1}: " + " ".join(f"{k}={v}" for k, v in status.items()) + cached,
                  flush=True)
        elif bar is None:
            print(f"iteration {row['iteration'] + 1}: {row['seconds']:.0f} s, compile included{cached}",
                  file=sys.stderr, flush=True)
            # smoothing=0: the rate is iterations over the time since this first row.
            bar = tqdm(total=run.iterations, initial=row["iteration"] + 1, unit="it", dynamic_ncols=True,
                       smoothing=0, desc="training")
            bar.set_postfix(status)
        else:
            bar.set_postfix(status, refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    print(report.summary_table(run.task, rows, output))
    print(f"plot: {os.path.join(output, run_files.PLOT)}")
    return 0


def _beating(rows, first: Heartbeat, following):
    """``rows``, each iteration under a heartbeat: ``first`` until the first row, then
    ``following(row)`` from when the loop's body has handled a row until the next one (or
    until the loop ends or fails)."""
    heartbeat = first.start()
    try:
        for row in rows:
            heartbeat.stop()
            yield row
            heartbeat = following(row).start()
    finally:
        heartbeat.stop()


# The units a headline metric's name may end with; the progress line writes it after each value.
UNITS = ("deg", "cm", "mm", "m")


def headline_unit(headline: str) -> str:
    suffix = headline.rsplit("_", 1)[-1]
    return suffix if suffix in UNITS else ""


def _device(deterministic: bool) -> str:
    import jax

    platform = jax.devices()[0].platform
    # On a GPU the choice decides whether a rerun repeats this one bit for bit.
    return f"{platform} ({'deterministic' if deterministic else 'non-deterministic'} ops)" \
        if platform == "gpu" else platform


def compile_notice(task, platform: str, cache_directory=None) -> str:
    """The line printed before the first iteration, which compiles the whole GPS iteration
    first (minutes on a CPU for an MJX task): says so, with the task's measured CPU figure
    where the compile cache is empty (else the programs may well be read back in seconds)."""
    seconds = getattr(task, "cpu_compile_seconds", None)
    if cache_directory and os.path.isdir(cache_directory) and os.listdir(cache_directory):
        return "compiling the first iteration, or reading it from the compile cache..."
    if platform == "cpu" and seconds:
        estimate = f"about {seconds / 60:.0f} min" if seconds >= 120 else f"about {seconds:.0f} s"
        return (f"compiling the first iteration ({estimate} on a 2-core CPU; seconds when the compile "
                f"cache holds it)...")
    return "compiling the first iteration..."


if __name__ == "__main__":
    status = main()
    # Done (or already reported): a Ctrl-C during the interpreter's teardown would turn
    # this status into a silent death by SIGINT (rc -2, seen when it came as a run ended).
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if status == INTERRUPTED:
        # The next iteration may still be running (its program was dispatched before the
        # Ctrl-C): the interpreter's exit would wait for it, up to a minute for a cuboid
        # iteration on a CPU. Everything kept is already whole on disk (no file work runs
        # outside interrupts_deferred, and checkpoints are written synchronously).
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)
