"""Environment.create reads dX and dO off the user's functions; the docs' own-system
example, which uses it, runs as written."""

import pathlib
import re

import jax
import jax.numpy as jnp
import pytest

from gpsjax import Environment

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _linear(**overrides):
    kwargs = dict(params={"A": jnp.eye(3)}, reset=lambda p, c: jnp.concatenate([c, jnp.zeros(1)]),
                  step=lambda p, x, u: p["A"] @ x + jnp.concatenate([u, jnp.zeros(1)]),
                  state=lambda p, x: x, observe=lambda p, x: jnp.concatenate([x, x ** 2]), dU=2,
                  condition=jnp.zeros(2))
    kwargs.update(overrides)
    return Environment.create(**kwargs)


def test_create_reads_the_dimensions_off_the_functions():
    env = _linear()
    assert (env.dX, env.dU, env.dO) == (3, 2, 6)
    assert _linear(observe=None).dO == 3  # the policy sees the state by default
    # A ShapeDtypeStruct is enough: nothing runs.
    assert _linear(condition=jax.ShapeDtypeStruct((2,), jnp.float32)).dX == 3
    assert _linear(obs_groups=[slice(3, 6), [0, 2]]).obs_groups == ((3, 6), (0, 2))


@pytest.mark.parametrize("overrides, message", [
    (dict(state=lambda p, x: jnp.outer(x, x)), "the state must be a 1-D float vector, got float32 (3, 3)"),
    (dict(observe=lambda p, x: (x > 0)), "the observation must be a 1-D float vector, got bool (3,)"),
    (dict(step=lambda p, x, u: jnp.concatenate([x, u])), "a step changes the state from (3,) to (5,)"),
    (dict(clip_action=lambda u: u[:1], step=lambda p, x, u: x), "clip_action turns [2] into (1,)"),
    (dict(reset=lambda p, c: c @ jnp.ones((3, 3))), "failed on the example condition: TypeError"),
    (dict(dU=0), "dU must be a positive int, got 0"),
    (dict(obs_groups=[(4, 7)]), "obs_groups: (4, 7) is not a non-empty range inside the 6 observations"),
    (dict(obs_groups=[(0, 3), slice(2, 4)]), "obs_groups: (2, 4) overlaps another group"),
    (dict(obs_groups=[(2, 2)]), "obs_groups: (2, 2) is not a non-empty range"),
    (dict(obs_groups=[(0, 1.5)]), "obs_groups: each group must be a (start, stop) pair of ints"),
])
def test_create_gives_one_line_errors(overrides, message):
    with pytest.raises(ValueError) as error:
        _linear(**overrides)
    assert message in str(error.value) and "\n" not in str(error.value)


@pytest.mark.slow
def test_the_algorithm_docs_own_system_example_runs(capsys):
    text = (ROOT / "docs" / "algorithm.md").read_text()
    section = text[text.index("## Using gps_iteration on your own system"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace = {}
    exec(compile(code, "docs/algorithm.md", "exec"), namespace)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 11 and lines[0].startswith("0 ")  # ten iterations, then the test cost
    first, last = (sum(float(v) for v in re.search(r"\[(.*?)\]", line).group(1).split()) for line in lines[::9][:2])
    assert last < 0.5 * first, lines  # the example learns: its sample cost falls
    assert jnp.isfinite(namespace["result"]["policy_test_cost"]).all()
