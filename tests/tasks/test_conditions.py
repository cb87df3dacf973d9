"""Stratified training conditions (GPSConfig.condition_sampling, gpsjax.run.task.StratifiedDraws).

The independent truths: a Latin hypercube puts exactly one of n values in each of a
column's n equally likely strata (checked with the distribution's own CDF), and pooled over
many streams its values follow the target distribution (Kolmogorov-Smirnov distance
against the closed-form CDF)."""

import statistics

import numpy as np
import pytest

from gpsjax.run.task import StratifiedDraws

NORMAL = statistics.NormalDist()


def _strata(probabilities: np.ndarray, n: int) -> np.ndarray:
    """[n, columns] stratum index of each value, each column sorted."""
    return np.sort(np.floor(probabilities * n).astype(int), axis=0)


def _ks_distance(values: np.ndarray, cdf) -> float:
    values = np.sort(values)
    empirical = np.arange(1, values.size + 1) / values.size
    return float(np.max(np.abs(empirical - cdf(values))))


@pytest.mark.parametrize("n", [1, 4, 7])
def test_each_column_has_one_value_per_stratum(n):
    draws = StratifiedDraws(np.random.default_rng(3), n)
    uniform = draws.uniform(-0.2, 0.6, (n, 5))
    normal = draws.normal(0.5, 0.1, (n, 3))
    flat = draws.uniform(1.0, 2.0, n)
    every = np.arange(n)[:, None]
    assert np.array_equal(_strata((uniform + 0.2) / 0.8, n), np.broadcast_to(every, (n, 5)))
    cdf = np.vectorize(NORMAL.cdf)((normal - 0.5) / 0.1)
    assert np.array_equal(_strata(cdf, n), np.broadcast_to(every, (n, 3)))
    assert np.array_equal(_strata((flat - 1.0)[:, None], n), every)


def test_pooled_draws_follow_the_distribution():
    # 2000 streams of 4: each value is still distributed as the task asks (the KS distance
    # of 8000 i.i.d. values exceeds 0.0215 with probability 0.1 % only).
    n, streams = 4, 2000
    uniform, normal = [], []
    for seed in range(streams):
        draws = StratifiedDraws(np.random.default_rng(seed), n)
        uniform.append(draws.uniform(-0.2, 0.2, n))
        normal.append(draws.standard_normal((n, 1))[:, 0])
    assert _ks_distance(np.concatenate(uniform), lambda v: (v + 0.2) / 0.4) < 0.0215
    assert _ks_distance(np.concatenate(normal), np.vectorize(NORMAL.cdf)) < 0.0215
    # ...while the 4 of one stream are spread: the span of each uniform draw is > half the range.
    spans = np.ptp(np.stack(uniform), axis=1) / 0.4
    assert spans.min() > 0.5 and abs(spans.mean() - 0.75) < 0.01


def test_columns_are_paired_at_random():
    # Strata are matched across columns by independent permutations: over many streams the
    # rank correlation of two columns averages 0 (a shared permutation would give 1).
    correlations = []
    for seed in range(500):
        a = StratifiedDraws(np.random.default_rng(seed), 6).uniform(0, 1, (6, 2))
        correlations.append(np.corrcoef(np.argsort(a[:, 0]), np.argsort(a[:, 1]))[0, 1])
    assert abs(np.mean(correlations)) < 0.05


def test_unsupported_draws_are_refused_by_name():
    draws = StratifiedDraws(np.random.default_rng(0), 4)
    with pytest.raises(AttributeError, match="rng.integers"):
        draws.integers(0, 3, 4)
    with pytest.raises(ValueError, match="draws of 4 values"):
        draws.uniform(0, 1, 3)


@pytest.mark.parametrize("name", ["finger", "cylinder", "cuboid"])
def test_task_training_conditions_stratified(name):
    """Each task's sampler runs under stratification; its uniform parts (the object's
    placement) then have one training condition per stratum; the unseen, validation and
    fresh streams are untouched."""
    import tasks

    task = tasks.get(name)
    random, stratified = task.training_conditions(5, 4), task.training_conditions(5, 4, "stratified")
    assert stratified.shape == random.shape and stratified.dtype == random.dtype
    assert not np.allclose(stratified, random)
    if name == "cuboid":
        from tasks import cuboid
        ranges = cuboid.POSITION_RANGE + cuboid.RPY_RANGE
        placement = stratified[:, 16:]
    elif name == "cylinder":
        from tasks import cylinder
        ranges = cylinder.TRAIN_RANGE
        placement = stratified[:, -2:]
    else:
        # The joint angles are normal draws clipped inside the ranges: the unclipped ones
        # keep one per quantile stratum of N(target, INITIAL_VARIANCE).
        from tasks import finger
        ranges, placement = (), stratified[:, :0]
        z = (stratified.astype(np.float64) - finger.target()) / np.sqrt(finger.INITIAL_VARIANCE)
        bins = np.floor(np.vectorize(NORMAL.cdf)(z) * 4).astype(int)
        limits = finger.joint_ranges()
        inside = ((stratified > limits[:, 0] + finger.LIMIT_MARGIN + 1e-6)
                  & (stratified < limits[:, 1] - finger.LIMIT_MARGIN - 1e-6))
        for column in range(16):
            kept = bins[inside[:, column], column]
            assert len(set(kept)) == len(kept), column
    for column, (low, high) in enumerate(ranges):
        if high > low:
            assert np.array_equal(_strata((placement[:, column:column + 1] - low) / (high - low), 4),
                                  np.arange(4)[:, None]), (name, column)
    with pytest.raises(ValueError, match="condition sampling must be one of"):
        task.training_conditions(5, 4, "sobol")


def test_config_and_build_run_use_it(tmp_path):
    import tasks
    from gpsjax.run import experiment
    from gpsjax.iteration.config import GPSConfig

    with pytest.raises(ValueError, match="condition_sampling must be one of"):
        GPSConfig(condition_sampling="grid")
    pointmass = tasks.get("pointmass")
    sizes = dict(iterations=1, T=3, conditions=4, samples=2, policy_hidden=(4,), dynamics_buffer=4,
                 policy_buffer=4, dynamics_clusters=2, policy_clusters=2)
    plain = experiment.build_run(str(tmp_path / "a"), pointmass, 2, dict(sizes), 3)
    spread = experiment.build_run(str(tmp_path / "b"), pointmass, 2, dict(sizes, condition_sampling="stratified"), 3)
    assert np.allclose(plain.problem.conditions, pointmass.training_conditions(2, 4))
    assert np.allclose(spread.problem.conditions, pointmass.training_conditions(2, 4, "stratified"))
    assert np.array_equal(plain.test_conditions, spread.test_conditions)


def test_thesis_conditions_are_the_facts_sheets():
    """``condition_sampling="thesis"`` replays the thesis code's fixed random streams; the
    independent truth is the facts sheet's list of its conditions c0-c3 (4 decimals)."""
    import tasks
    from tasks import cylinder

    rolled = tasks.get("cylinder").training_conditions(0, 4, "thesis")
    assert np.array_equal(rolled, tasks.get("cylinder").training_conditions(9, 4, "thesis"))  # seed-free
    np.testing.assert_allclose(rolled[:, 8:], [[0.0992, -0.0024], [0.0980, -0.0483],
                                                [0.0969, -0.0324], [0.1004, -0.0265]], atol=5e-5)
    c0 = np.array([0.1764, 1.34, -0.2021, 1.1241, 0.1868, 0.2023, 0.795, 0.5849])
    low = cylinder.joint_ranges()[:8, 0] + cylinder.LIMIT_MARGIN
    np.testing.assert_allclose(rolled[0, :8], np.maximum(c0, low), atol=5e-5)
    assert low[2] > c0[2]  # the thumb's middle joint starts below its limit, and is clipped as ours
    # Unlike many a seed's draws from the wider training range, all four lie inside the
    # unseen conditions' range of y, the coordinate that decides which tips touch.
    (y_low, y_high) = cylinder.POLICY_RANGE[1]
    assert np.all((rolled[:, 9] >= y_low) & (rolled[:, 9] <= y_high))
    # More conditions continue the same streams.
    np.testing.assert_array_equal(tasks.get("cylinder").training_conditions(0, 6, "thesis")[:4], rolled)

    box = tasks.get("cuboid").training_conditions(0, 4, "thesis")
    np.testing.assert_allclose(box[:, 16:], [
        [0.0992, 0.0044, 0.0, -0.1182, 0.0227, -0.2247],
        [0.0980, -0.0071, 0.0, 0.0682, -0.0050, -0.1928],
        [0.0969, -0.0031, 0.0, -0.1438, -0.0181, -0.1783],
        [0.1004, -0.0016, 0.0, 0.1873, -0.0112, -0.1848]], atol=5e-5)
    with pytest.raises(ValueError, match="not defined for task 'finger'"):
        tasks.get("finger").training_conditions(0, 4, "thesis")


def test_cylinder_jitter_moves_the_placement_only():
    """The cylinder's condition_jitter_scale has one entry per condition value and is
    non-zero exactly on the object-frame x, y placement (the last two values)."""
    import tasks

    task = tasks.get("cylinder")
    conditions = task.sample_conditions(np.random.default_rng(0), 3)
    scale = np.asarray(task.condition_jitter_scale)
    assert scale.shape == conditions.shape[1:]
    assert np.flatnonzero(scale).tolist() == [conditions.shape[1] - 2, conditions.shape[1] - 1]


def test_cylinder_input_noise_blurs_the_position_input_only():
    """The cylinder's policy_input_noise_scale has one entry per observation and is 1 (a
    metre) exactly on the two entries the observation takes from the cylinder's placement:
    MuJoCo C's observation of a state moves there, and only there, with the placement."""
    import mujoco

    from gpsjax.allegro import hand

    import tasks
    from tasks import cylinder

    task = tasks.get("cylinder")
    scale = np.asarray(task.policy_input_noise_scale)
    mj_model = mujoco.MjModel.from_xml_path(str(hand.scene_path("cylinder")))
    observe = cylinder.observe_fn(mj_model)
    data = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, data)

    def observation(mocap_pos):
        data.mocap_pos[0] = mocap_pos
        state = cylinder.sim.SimState(data=data, readings=np.zeros(2 * cylinder.tactile.TAXELS_PER_TIP))
        return np.asarray(observe(None, state))

    base = data.mocap_pos[0].copy()
    moved = observation(base + [0.003, -0.002, 0.0]) - observation(base)
    assert scale.shape == moved.shape
    assert np.flatnonzero(scale).tolist() == np.flatnonzero(np.abs(moved) > 1e-6).tolist()
    np.testing.assert_array_equal(scale[scale > 0], 1.0)
