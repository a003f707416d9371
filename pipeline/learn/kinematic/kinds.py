"""Joint and loss kinds, the tangent-slot layout and the constants the kinematic models share."""
from __future__ import annotations

import enum
import math
from collections.abc import Sequence

from pipeline.errors import BodySchemaError
from pipeline.params import MAX_CHAIN_JOINTS as MAX_CHAIN_JOINTS

# MAX_CHAIN_JOINTS: the longest chain fitted. Starts: one and two joints from their geometry (`fit_kinematic`), three and
# four from a harmonic regression (`_init_long_chain`; random chains of 3 and 4 revolute joints are
# recovered to the noise in 4 to 5 iterations). Longer chains cost ``(1 + k)^2 9^k`` values per model
# in the moment normal equations (200 MB at six joints): calibrate those from a URDF instead.
HOME_SLOTS = 6
"""Tangent slots of the home transform: body-frame translation (3, m), then rotation (3, rad)."""
JOINT_SLOTS = 5
"""Tangent slots per joint: ``rho_x, rho_y`` (m), ``phi_x, phi_y`` (rad) of its frame, ``ds`` of its scale."""

_LOG_2PI = math.log(2.0 * math.pi)
_CHI3_MEDIAN = 1.5382  # median of a chi distribution with 3 degrees of freedom
# Rank test of the normal matrix: eigenvalues below this fraction of the largest are directions
# the data do not determine (the pseudo-inverse drops them; a model that needs one is degenerate).
_RANK_RTOL = 1e-10
_MAX_DAMPING = 1e10
# A model whose residual variance factor exceeds this is a misfit; it gets this many iterations.
_MISFIT_FACTOR = 9.0
_MISFIT_ITERATIONS = 2
# ...or this many for a chain of three or more joints: its start (`_init_long_chain`) is rougher, and
# two iterations left a third of the five-joint chains of a test far from their minimum
_MISFIT_ITERATIONS_LONG = 12
# Per-sample values a chunk of the optimiser's batch may hold (about 4 MB of float64).
_CHUNK_VALUES = 500_000
_NOT_MOVED = "no first-order effect on it, or another joint explains it alone"


class KinematicInputError(BodySchemaError):
    """Invalid arguments to a kinematic fit or prediction (shapes, non-finite inputs, options)."""


class JointKind(str, enum.Enum):
    """Kind of one joint of a kinematic local model."""

    REVOLUTE = "revolute"
    PRISMATIC = "prismatic"

    @property
    def n_params(self) -> int:
        """Parameters of the joint: axis direction 2, position 2 (revolute only), scale 1."""
        return 5 if self is JointKind.REVOLUTE else 3


class RobustLoss(str, enum.Enum):
    """Loss ``rho(u)`` of a sample's scaled squared residual ``u = z^2 / (6 f_scale^2)``
    (scipy.optimize.least_squares's conventions: ``rho(u) ~ u`` for small ``u``)."""

    LINEAR = "linear"  # rho = u: plain least squares
    SOFT_L1 = "soft_l1"  # rho = 2 (sqrt(1 + u) - 1)
    HUBER = "huber"  # rho = u below 1, 2 sqrt(u) - 1 above
    CAUCHY = "cauchy"  # rho = log(1 + u)


def n_params(kinds: Sequence[JointKind | str]) -> int:
    """Parameter count of a model: 6 (home) + 5 per revolute + 3 per prismatic joint."""
    return HOME_SLOTS + sum(JointKind(k).n_params for k in kinds)


def rows_needed(kinds: Sequence[JointKind | str], *, translation_only: bool = False) -> int:
    """Training rows a model of ``kinds`` needs by default (`fit_kinematic`'s ``min_rows``): more
    residuals than parameters plus one sample, ``ceil(n_params / 6) + 1`` (3 residuals per row and no
    home rotation for a translation-only model)."""
    if translation_only:
        return math.ceil((n_params(kinds) - 3) / 3) + 1
    return math.ceil(n_params(kinds) / 6) + 1
