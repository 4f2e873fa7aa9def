r"""Tensor-train KB-Maps: exact forward kinematics of a d-joint chain from O(d) samples.

Why a KB-Map's control tensor has tensor-train rank ≤ 4 (MATH.md §8)
--------------------------------------------------------------------
A serial chain's forward kinematics is ``T(θ) = T_0 · A_1(θ_1) ⋯ A_d(θ_d) · T_end`` where each
``A_k`` is a 4x4 matrix *affine* in the joint's trigonometric features: for a URDF joint with
origin ``O_k`` and unit axis ``a_k`` (``K`` its cross-product matrix),

    revolute:   A_k = O_k · Rot(a_k, θ) = O_k · [(I + K²) + cos θ · (-K²) + sin θ · K]
    prismatic:  A_k = O_k · Trans(a_k · u) = O_k · [I + u · E(a_k)].

So every output ``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R`` with ``C_k(θ_k) = Σ_j φ_j(θ_k) G_k[j]``
(``φ = [1, cos θ, sin θ]`` or ``[1, s]`` for a prismatic joint, ``s`` its position mapped to
[-1, 1]), ``G_k (n_k, 4, 4)`` the *cores*, ``L`` the left boundary (output rows of ``T_0``) and
``R`` the right boundary (``T_end`` times the tool point). A dense KB-Map stores the full
coefficient tensor ``(3,)*d + (out,)``: ``3^d`` control points and at least ``3^d`` samples to
fit them (the paper's own limitation). The cores hold ~``48·d`` numbers, evaluation is ``d``
small matrix products per sample, and every revolute/prismatic chain is represented exactly,
as well as deformations a rigid model cannot express (the cores are free 4x4 matrices).

The KB-Map bases are exact linear re-parametrisations of the trigonometric basis
(:func:`kbmap_torch.basis.revolute_matrix`: ``φ_KB = M · [1, cos, sin]``), so the cores convert
to a dense :class:`~kbmap_torch.KBMapLayer` exactly by one 3x3 change of basis per joint
(:meth:`TensorTrainKBMap.to_dense`), and back by TT-SVD (:meth:`TensorTrainKBMap.from_dense`).

Output layouts
--------------
The product ``M(θ) = L · C_1 ⋯ C_d · R`` is a ``(p, q)`` matrix per sample.

* ``"vector"``: ``L (out, r)``, ``R (r, 1)``: ``out`` outputs (3 for a position model).
* ``"pose"``: ``L (3, r)``, ``R (r, 4)``: ``M`` is the top 3x4 block of the end pose, returned in
  the 12-feature layout ``[x, y, z, R00, R01, ..., R22]`` of :mod:`kbmap_torch.pose`. A single
  right vector cannot produce the rotation columns, hence the ``(r, 4)`` right boundary.
* ``"points"``: ``L (3, r)``, ``R (r, n)``: ``n`` tool points of one rigid body (e.g. the four
  mocap markers of the TIAGo data), ``out = 3 n`` outputs ``[x1, y1, z1, x2, ...]``.

Fitting
-------
:meth:`TensorTrainKBMap.fit` is nonlinear least squares (the model is multilinear in the cores):
Levenberg-Marquardt on all parameters with the analytic parameter Jacobian, from several starts
(random rigid chains turned into cores, or the prior's cores), optionally after alternating-
least-squares (ALS) sweeps; the starts race (short budget each, the best continues) and the
one with the lowest objective is kept. A ridge toward a prior's cores, with the boundaries
free, turns the fit into a calibration method (:func:`kbmap_torch.calibration.calibrate`).
Everything runs in float64.

Modules: :mod:`._model` (the module, conversions), :mod:`._geometry` (rigid chains as cores),
:mod:`._kernels` (contractions), :mod:`._fit` (Levenberg-Marquardt, :class:`TTFitReport`),
:mod:`._numpy` (the value and Jacobian in numpy for small batches, :class:`TTNumpyKinematics`,
and the rule :func:`numpy_route` that sends a small batch there).
"""

from ._fit import TTFitReport as TTFitReport
from ._geometry import ChainGeometry as ChainGeometry
from ._geometry import chain_geometry as chain_geometry
from ._model import LAYOUTS as LAYOUTS
from ._model import TensorTrainKBMap as TensorTrainKBMap
from ._numpy import SMALL_BATCH as SMALL_BATCH
from ._numpy import TTNumpyKinematics as TTNumpyKinematics
from ._numpy import numpy_route as numpy_route

__all__ = [
    "LAYOUTS",
    "SMALL_BATCH",
    "ChainGeometry",
    "TTFitReport",
    "TTNumpyKinematics",
    "TensorTrainKBMap",
    "chain_geometry",
    "numpy_route",
]
