"""Parametric kinematic local models: rigid links, revolute and prismatic joints and chains of them.

A local model predicts the relative transform ``a_from_b`` of two body parts from the commands of
an action subset of ``k`` actions (``k = 0``: the rigid model). It is a product of exponentials
(POE) written in frame ``a`` at a reference command ``r`` (the training mean of each action)::

    a_from_b(q) = T_1(s_1 (q_c1 - r_c1)) T_2(s_2 (q_c2 - r_c2)) ... T_k(...) · home
    T_i(alpha)  = F_i · J(alpha) · F_i^-1

``F_i`` is the frame of the ``i``-th joint of the chain (counted from ``a``) at the reference
command, in frame ``a``: its z axis is the joint axis, its origin (revolute) a point on the axis.
``J(alpha)`` is a rotation about z by ``alpha`` radians (revolute) or a translation along z by
``alpha`` metres (prismatic); ``s_i`` is the joint's scale (radians or metres per unit of command,
so a gear ratio or a command in other units is learned, not assumed) and ``c_i`` the action column
that drives the ``i``-th joint (`KinematicFit.order`). ``home`` is ``a_from_b`` at the reference.
This is the form ``A J_1(s_1 q_1) B_1 J_2(s_2 q_2) B_2 ...`` with the fixed offsets absorbed:
`describe` gives that form back (``A = F_1'``, ``B_i = F_i'^-1 F_i+1'``, ``B_k = F_k'^-1 home``).

Parameters and redundancies. The fitted state is kept as transforms (``home``, ``F_i``) and
scales; the optimiser and the covariance work in a minimal tangent space, ``6 + 5`` per revolute
and ``6 + 3`` per prismatic joint:

- ``home``: a body-frame perturbation ``home <- home · exp(rho, phi)``, 6 slots (rho metres, phi rad);
- each joint: ``F_i <- F_i · exp(rho_x, rho_y, 0, phi_x, phi_y, 0)`` and ``s_i <- s_i + ds``, 5 slots
  ``[rho_x, rho_y, phi_x, phi_y, ds]``. Turning ``F_i`` about its own z or sliding it along z does
  not change ``T_i`` (nor, for a prismatic joint, moving its origin at all), so those directions
  are not parameters: a revolute joint has 5 (axis direction 2, axis position 2, scale 1), a
  prismatic joint 3 (direction 2, scale 1; its two ``rho`` slots are kept at zero). The sign
  ambiguity (axis, scale) = (-axis, -scale) is a discrete one and is harmless to the optimiser;
  `describe` reports the scale as positive. ``covariance`` is ``(m, 6 + 5k, 6 + 5k)`` in this slot
  layout (home first, then each joint in chain order; unused prismatic slots are zero), computed
  with a pseudo-inverse, so a direction the data does not determine does not poison the others.

Residuals, per sample: the translation difference ``t_pred - t_obs`` (metres, frame a) divided by
``sigma_t`` and the rotation ``log(R_pred R_obs^T)`` (radians) divided by ``sigma_r`` (both
per-axis standard deviations). A sample's squared norm ``z^2`` goes through a robust loss
(`RobustLoss`) that bends at ``z^2 = 6 f_scale^2`` (a sample whose RMS whitened component exceeds
``f_scale``). Optional per-sample weights multiply a sample's loss; masked rows are ignored.

The optimiser is Levenberg-Marquardt with iteratively reweighted (IRLS) normal equations, all
models of a call in one batch, in cache-sized chunks; a model leaves the batch when its next step
would move it by about 1 % of a standard error. It works in coefficient space: a chain's
``[R | t]`` is multilinear in the per-joint bases ``(1, cos, sin)`` (revolute) and ``(1, alpha)``
(prismatic), so predictions, the analytic Jacobian and the normal matrix come from batched matrix
products with per-model coefficients and moments of that basis, never from per-sample 3x3
products (numpy's per-sample small products were the cost). The rotation error is the exact
geodesic angle (from the chordal distance ``sqrt(8) sin(angle/2)``); the normal matrix equals that
of the rotation-vector residual, and the gradient is the geodesic one (`_normal_equations`). A
model whose residuals stay above three times the given noise (a pair moved by actions outside
the subset) gets two iterations: its exact minimum does not matter. `_jacobian` gives the same
derivatives per sample for the covariance's delta method and for `pipeline.learn.refine`.

Initialisation is from the data (`fit_kinematic` documents each kind). A chain's joint order from
``a`` to ``b`` is not known: both orders of a two-joint chain (and, for two revolute joints, two
more starts) are fitted in the same batch, a start far behind its model's best leaves early, and
the lowest robust cost is kept; two prismatic joints commute, so they get one order. Chains of
three and four joints start from a harmonic regression of the rotations (or, for a part seen as
positions, of its origin) on every joint's angle, in the command's order and its reverse
(`_init_long_chain`); longer chains (`MAX_CHAIN_JOINTS`) are fitted pose by pose, from scratch, by
`pipeline.learn.kinematic.chain`.

Degenerate input never raises: a model with too few rows, a constant action, or a joint whose
axis or motion the data do not determine is marked not usable (`KinematicFit.usable`, with a
reason) and predicts its robust rigid mean (its scales are set to 0). "Usable" means identifiable,
not a good fit: a model of the wrong actions is usable and shows its misfit in its residual
sigmas and held-out errors. Invalid arguments raise `KinematicInputError`.

Beyond single fits: `fit_subsets` fits every action subset of a candidate set in a few batches
(a per-joint kind decision; chains only for pairs both joints move), `fit_correction` adds a GP on
the residual transform of a kinematic mean (interpolates like a GP, extrapolates like the joints),
and `describe` gives a model in URDF joint form.

The package, in the order its modules build on each other:

- ``kinds``: joint and loss kinds, the tangent-slot layout, shared constants;
- ``so3``: small SO(3) / SE(3) helpers on stacks;
- ``results``: `KinematicFit` and picking or joining models (`select`, `concatenate`);
- ``forward``: the model state, forward kinematics and the analytic Jacobian;
- ``solver``: the robust loss and the batched Levenberg-Marquardt core (coefficient space);
- ``starts``: starting states from the data;
- ``validation``: input checks, warm starts, robust residual statistics;
- ``predict``: prediction, predictive variance, held-out errors, BIC, the joint-kind decision;
- ``fit``: `fit_kinematic`, `fit_subsets`, the motion tests, the covariance;
- ``correction``: a kinematic mean with a GP correction;
- ``storage``: arrays for storage, `describe`;
- ``chain``: serial chains of any length from scratch (not imported here: ``from
  pipeline.learn.kinematic import chain``).
"""
from __future__ import annotations

# names this package's modules use from elsewhere, importable from here as from the single module it was
from pipeline.errors import BodySchemaError as BodySchemaError
from pipeline.learn.gp import BatchFit as BatchFit
from pipeline.learn.gp import GPGrid as GPGrid
from pipeline.learn.gp import HeldOutErrors as HeldOutErrors
from pipeline.learn.gp import fit_batch as fit_batch
from pipeline.learn.gp import predict_mean as predict_mean
from pipeline.learn.gp import single_blas_thread as single_blas_thread
from pipeline.learn.kinematic.correction import (  # the package's names, and the internals other modules use
    CorrectedFit as CorrectedFit,
)
from pipeline.learn.kinematic.correction import fit_correction as fit_correction
from pipeline.learn.kinematic.correction import predict_corrected as predict_corrected
from pipeline.learn.kinematic.fit import SubsetFits as SubsetFits
from pipeline.learn.kinematic.fit import _best_per_owner as _best_per_owner
from pipeline.learn.kinematic.fit import _covariance as _covariance
from pipeline.learn.kinematic.fit import _fit as _fit
from pipeline.learn.kinematic.fit import _interaction_statistics as _interaction_statistics
from pipeline.learn.kinematic.fit import _joint_degeneracy as _joint_degeneracy
from pipeline.learn.kinematic.fit import _motion_statistics as _motion_statistics
from pipeline.learn.kinematic.fit import _translation_targets as _translation_targets
from pipeline.learn.kinematic.fit import (  # the package's names, and the internals other modules use
    fit_kinematic as fit_kinematic,
)
from pipeline.learn.kinematic.fit import fit_subsets as fit_subsets
from pipeline.learn.kinematic.fit import moving_actions as moving_actions
from pipeline.learn.kinematic.forward import _basis as _basis
from pipeline.learn.kinematic.forward import _Forward as _Forward
from pipeline.learn.kinematic.forward import _forward as _forward
from pipeline.learn.kinematic.forward import _forward_direct as _forward_direct
from pipeline.learn.kinematic.forward import _inactive_slots as _inactive_slots
from pipeline.learn.kinematic.forward import _jacobian as _jacobian
from pipeline.learn.kinematic.forward import _joint_basis as _joint_basis
from pipeline.learn.kinematic.forward import _joint_terms as _joint_terms
from pipeline.learn.kinematic.forward import _retract as _retract
from pipeline.learn.kinematic.forward import (  # the package's names, and the internals other modules use
    _State as _State,
)
from pipeline.learn.kinematic.kinds import _CHI3_MEDIAN as _CHI3_MEDIAN
from pipeline.learn.kinematic.kinds import _CHUNK_VALUES as _CHUNK_VALUES
from pipeline.learn.kinematic.kinds import _LOG_2PI as _LOG_2PI
from pipeline.learn.kinematic.kinds import _MAX_DAMPING as _MAX_DAMPING
from pipeline.learn.kinematic.kinds import _MISFIT_FACTOR as _MISFIT_FACTOR
from pipeline.learn.kinematic.kinds import _MISFIT_ITERATIONS as _MISFIT_ITERATIONS
from pipeline.learn.kinematic.kinds import _MISFIT_ITERATIONS_LONG as _MISFIT_ITERATIONS_LONG
from pipeline.learn.kinematic.kinds import _NOT_MOVED as _NOT_MOVED
from pipeline.learn.kinematic.kinds import _RANK_RTOL as _RANK_RTOL
from pipeline.learn.kinematic.kinds import HOME_SLOTS as HOME_SLOTS
from pipeline.learn.kinematic.kinds import JOINT_SLOTS as JOINT_SLOTS
from pipeline.learn.kinematic.kinds import (  # the package's names, and the internals other modules use
    MAX_CHAIN_JOINTS as MAX_CHAIN_JOINTS,
)
from pipeline.learn.kinematic.kinds import JointKind as JointKind
from pipeline.learn.kinematic.kinds import KinematicInputError as KinematicInputError
from pipeline.learn.kinematic.kinds import RobustLoss as RobustLoss
from pipeline.learn.kinematic.kinds import n_params as n_params
from pipeline.learn.kinematic.kinds import rows_needed as rows_needed
from pipeline.learn.kinematic.predict import SingleModel as SingleModel
from pipeline.learn.kinematic.predict import (  # the package's names, and the internals other modules use
    _chain_inputs as _chain_inputs,
)
from pipeline.learn.kinematic.predict import bic as bic
from pipeline.learn.kinematic.predict import decide_joint_kind as decide_joint_kind
from pipeline.learn.kinematic.predict import explains as explains
from pipeline.learn.kinematic.predict import heldout_errors as heldout_errors
from pipeline.learn.kinematic.predict import predict as predict
from pipeline.learn.kinematic.predict import reanchor as reanchor
from pipeline.learn.kinematic.predict import translation_variance as translation_variance
from pipeline.learn.kinematic.results import _PER_MODEL as _PER_MODEL
from pipeline.learn.kinematic.results import (  # the package's names, and the internals other modules use
    KinematicFit as KinematicFit,
)
from pipeline.learn.kinematic.results import KinematicHeldOutErrors as KinematicHeldOutErrors
from pipeline.learn.kinematic.results import _model_indices as _model_indices
from pipeline.learn.kinematic.results import concatenate as concatenate
from pipeline.learn.kinematic.results import select as select
from pipeline.learn.kinematic.so3 import (  # the package's names, and the internals other modules use
    _cross as _cross,
)
from pipeline.learn.kinematic.so3 import _exp_so3 as _exp_so3
from pipeline.learn.kinematic.so3 import _frame_from_axis as _frame_from_axis
from pipeline.learn.kinematic.so3 import _homogeneous as _homogeneous
from pipeline.learn.kinematic.so3 import _log_relative as _log_relative
from pipeline.learn.kinematic.so3 import _rotation_about as _rotation_about
from pipeline.learn.kinematic.so3 import _rotation_terms as _rotation_terms
from pipeline.learn.kinematic.so3 import _skew as _skew
from pipeline.learn.kinematic.so3 import _top_eigenvector as _top_eigenvector
from pipeline.learn.kinematic.solver import _ROTATION_ENTRIES as _ROTATION_ENTRIES
from pipeline.learn.kinematic.solver import _ROTATION_ROWS as _ROTATION_ROWS
from pipeline.learn.kinematic.solver import _TRANSLATION_ENTRIES as _TRANSLATION_ENTRIES
from pipeline.learn.kinematic.solver import _TRANSLATION_ROWS as _TRANSLATION_ROWS
from pipeline.learn.kinematic.solver import _chunks as _chunks
from pipeline.learn.kinematic.solver import _Coefficients as _Coefficients
from pipeline.learn.kinematic.solver import _coefficients as _coefficients
from pipeline.learn.kinematic.solver import _Data as _Data
from pipeline.learn.kinematic.solver import _evaluate as _evaluate
from pipeline.learn.kinematic.solver import _Evaluation as _Evaluation
from pipeline.learn.kinematic.solver import _kron as _kron
from pipeline.learn.kinematic.solver import _levenberg_marquardt as _levenberg_marquardt
from pipeline.learn.kinematic.solver import _normal_equations as _normal_equations
from pipeline.learn.kinematic.solver import (  # the package's names, and the internals other modules use
    _Objective as _Objective,
)
from pipeline.learn.kinematic.solver import _output_whitening as _output_whitening
from pipeline.learn.kinematic.solver import _race as _race
from pipeline.learn.kinematic.solver import _scale_values as _scale_values
from pipeline.learn.kinematic.solver import _slot_permutation as _slot_permutation
from pipeline.learn.kinematic.solver import _Solution as _Solution
from pipeline.learn.kinematic.solver import _stop_limit as _stop_limit
from pipeline.learn.kinematic.solver import _tensor_basis as _tensor_basis
from pipeline.learn.kinematic.solver import _term_slopes as _term_slopes
from pipeline.learn.kinematic.solver import _variance_factor as _variance_factor
from pipeline.learn.kinematic.starts import _angle_about as _angle_about
from pipeline.learn.kinematic.starts import _angle_line as _angle_line
from pipeline.learn.kinematic.starts import (  # the package's names, and the internals other modules use
    _chordal_mean as _chordal_mean,
)
from pipeline.learn.kinematic.starts import _circle_axis as _circle_axis
from pipeline.learn.kinematic.starts import _harmonic_axes as _harmonic_axes
from pipeline.learn.kinematic.starts import _harmonic_rotation_axes as _harmonic_rotation_axes
from pipeline.learn.kinematic.starts import _init_long_chain as _init_long_chain
from pipeline.learn.kinematic.starts import _init_revolute_pair as _init_revolute_pair
from pipeline.learn.kinematic.starts import _init_revolute_peeled as _init_revolute_peeled
from pipeline.learn.kinematic.starts import _init_revolute_rotation as _init_revolute_rotation
from pipeline.learn.kinematic.starts import _init_rigid as _init_rigid
from pipeline.learn.kinematic.starts import _init_translation as _init_translation
from pipeline.learn.kinematic.starts import _initial_states as _initial_states
from pipeline.learn.kinematic.starts import _merge_states as _merge_states
from pipeline.learn.kinematic.starts import _rotation_kron as _rotation_kron
from pipeline.learn.kinematic.starts import _translation_start as _translation_start
from pipeline.learn.kinematic.storage import _joint_motion as _joint_motion
from pipeline.learn.kinematic.storage import describe as describe
from pipeline.learn.kinematic.storage import from_arrays as from_arrays
from pipeline.learn.kinematic.storage import (  # the package's names, and the internals other modules use
    to_arrays as to_arrays,
)
from pipeline.learn.kinematic.validation import _masked_median as _masked_median
from pipeline.learn.kinematic.validation import _objective as _objective
from pipeline.learn.kinematic.validation import _parse_kinds as _parse_kinds
from pipeline.learn.kinematic.validation import (  # the package's names, and the internals other modules use
    _robust_sigma as _robust_sigma,
)
from pipeline.learn.kinematic.validation import _state_of as _state_of
from pipeline.learn.kinematic.validation import _validate as _validate
from pipeline.learn.kinematic.validation import _warm_order as _warm_order
from pipeline.learn.kinematic.validation import _warm_reference as _warm_reference
from pipeline.learn.kinematic.validation import _warm_state as _warm_state
from pipeline.transforms import geodesic_angle as geodesic_angle
from pipeline.transforms import invert as invert
from pipeline.transforms import project_to_rotation as project_to_rotation
from pipeline.transforms import transform_from_vector as transform_from_vector
from pipeline.transforms import vector_from_transform as vector_from_transform
