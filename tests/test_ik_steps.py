"""The residual-space (dual) damped step of position targets against the joint-space one."""

from __future__ import annotations

import pytest
import torch

from kbmap_torch.ik._dls import _solve_dual3

F64 = torch.float64


@pytest.mark.parametrize("d", [4, 7])
def test_dual_step_equals_the_joint_space_step_with_held_joints(d: int) -> None:
    g = torch.Generator().manual_seed(d)
    m = 64
    je = torch.randn(m, 3, d, generator=g, dtype=F64)
    je[:5, :, 1] = 0.0  # a joint with no effect: only the floor keeps the system definite
    e = torch.randn(m, 3, generator=g, dtype=F64)
    w = torch.tensor([1.0, 2.0, 0.5], dtype=F64)
    lam = 10.0 ** torch.empty(m, dtype=F64).uniform_(-6, 2, generator=g)
    free = (torch.rand(m, d, generator=g, dtype=F64) > 0.3).to(F64)
    jf = je * free[:, None, :]
    diag = (je * je * w[:, None]).sum(1)
    dvec = lam[:, None] * diag + 1e-9
    dq, ok = _solve_dual3(jf, 1.0 / dvec, 1.0 / w, e)
    # reference: the reduced joint-space system (JᵀWJ + D) on the free joints, identity on held
    a = jf.mT @ (jf * w[:, None])
    h = a + torch.diag_embed(dvec)
    h = h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
    ref = torch.linalg.solve(h, (jf.mT @ (w * e)[:, :, None])[:, :, 0])
    assert bool(ok.all())
    torch.testing.assert_close(dq, ref * free, rtol=1e-9, atol=1e-12)
    assert bool((dq[free == 0] == 0).all())  # held joints do not move
