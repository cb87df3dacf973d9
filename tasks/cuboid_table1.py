"""The cuboid trained on the thesis text's Table 1 range: the row beside ``tasks.cuboid``.

Everything of ``tasks.cuboid`` (scene, reset, state, cost, metrics, defaults), except the
box poses its training conditions draw from. Table 1 gives x 0.1 +- 0.05 m, y +- 0.01 m,
z 0, roll +- 11.5 deg, pitch +- 1.7 deg and yaw 11.3 +- 1.7 deg; the thesis code drew x
from 0.1 +- 0.005 m (``tasks.cuboid``'s range). The angles are the code's rounded to a
tenth of a degree (0.2 rad = 11.46 deg, 0.03 rad = 1.72 deg, pi/16 = 11.25 deg). Table 1
centres the start yaw on its target yaw (11.3 deg, its frame); here it is centred on this
scene's target yaw, -pi/16, so that the task stays the 45 deg roll without a yaw turn.
So the one real difference is x, ten times wider.

Over that x range only 55 % of the draws end the settle with three or more tips on the
box, and none with x in [0.12, 0.15] (docs/model.md, "The cuboid's settle"): such a
training condition is a box that falls whatever its controller does. The range is kept
as Table 1 states it, since whether the thesis' results came from it is the question
this row answers.

Unseen, validation and fresh conditions are the cuboid's own (the code's range, the same
streams): every cuboid setting is measured on one fixed set of poses, so this row and
the defaults' differ by what they trained on alone.
``python scripts/train.py --task cuboid-table1`` runs it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tasks import cuboid

POSITION_RANGE = ((0.05, 0.15), (-0.01, 0.01), (0.0, 0.0))
RPY_RANGE = tuple(np.deg2rad(bounds) for bounds in ((-11.5, 11.5), (-1.7, 1.7), (-11.3 - 1.7, -11.3 + 1.7)))


def sample_training_conditions(rng: np.random.Generator, n: int) -> np.ndarray:
    """[n, 22] as ``cuboid.sample_conditions``, the box pose from Table 1's ranges."""
    return cuboid.sample_conditions(rng, n, POSITION_RANGE, RPY_RANGE)


TASK = dataclasses.replace(
    cuboid.TASK,
    name="cuboid-table1",
    description="reconfiguring the cuboid, trained on the thesis text's Table 1 poses (x 0.1 +- 0.05 m)",
    sample_conditions=sample_training_conditions,
    # Tested, validated and evaluated on the cuboid's own poses (the same streams).
    sample_unseen_conditions=cuboid.sample_conditions,
    # The thesis code's four conditions come from its own (narrow) range, not Table 1's.
    thesis_conditions=None,
)
