"""The evaluation backends of a dense KB-Map, one module each, and the function choosing one.

Every backend has the signature ``(net, constants, theta (B, d), with_jacobian) -> (value (B,
out), Jacobian (B, out, d) or None)``; ``net`` is the control net ``(N, out)``, or for the
low-rank backend its factors (``LowRankCache.factors``); ``constants`` the
:class:`EvalConstants` of the layout in ``theta``'s dtype and device. :func:`select_backend`
(:mod:`.select`) chooses, from the batch size, grad mode, tracing, device and the net's rank;
``KBMapLayer`` (``kbmap_torch/layer.py``) holds the parameters and calls them. The numpy backend
for small batches lives in :mod:`kbmap_torch._small_eval` (it reads the same constants). All are
tested against :func:`contract_reference` and ``torch.func.jacrev`` in float64
(tests/test_layer.py, tests/test_dense_paths.py, tests/test_small_paths.py).
"""

from ._common import EvalConstants, features_x, joint_bases, khatri_rao
from .blocks import contract_blocks
from .few_kernel import contract_small
from .lowrank import LowRankCache, contract_lowrank
from .reference import contract_reference
from .select import Backend, select_backend

__all__ = [
    "Backend",
    "EvalConstants",
    "LowRankCache",
    "contract_blocks",
    "contract_lowrank",
    "contract_reference",
    "contract_small",
    "features_x",
    "joint_bases",
    "khatri_rao",
    "select_backend",
]
