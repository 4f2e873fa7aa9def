"""Throughput of a :class:`~kbmap_torch.TensorTrainKBMap`: samples per second of the forward
pass and of the forward pass with the joint Jacobian (medians of repeated timed calls)."""

from __future__ import annotations

from torch import Tensor

from ..benchmarks import time_call
from ._model import TensorTrainKBMap

__all__ = ["benchmark_rows"]


def benchmark_rows(model: TensorTrainKBMap, theta: Tensor, *, repeats: int = 5) -> dict[str, float]:
    """Median throughput (samples/s) of ``forward`` and ``forward_and_jacobian`` on ``theta``.

    ``theta (B, d)`` in the model's dtype; timed with :func:`kbmap_torch.benchmarks.time_call`
    (under ``torch.no_grad()``).
    """
    t = theta.to(model.dtype)
    n = t.shape[0]
    fwd = time_call(lambda: model.forward(t), repeats=repeats, min_time=0.0)
    jac = time_call(lambda: model.forward_and_jacobian(t), repeats=repeats, min_time=0.0)
    return {"forward": fwd.rate(n), "jacobian": jac.rate(n)}
