"""PSOM baseline: Lagrange lattice interpolation, least-squares lattice fit, associative completion.

Ground truths are independent of the implementation: explicit polynomials (a tensor-product
Lagrange interpolant reproduces every polynomial of degree < knots per axis), the knot values
themselves, autograd, and the closed-form DH FK of tests/reference.py.
"""

from __future__ import annotations

import math

import numerics
import pytest
import torch
from paper.psom import PSOM, PSOMCompletion, lagrange_basis
from reference import PAPER_2R, dh_fk

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _torus(theta: torch.Tensor) -> torch.Tensor:
    return dh_fk(theta, PAPER_2R["a"], PAPER_2R["d"], PAPER_2R["alpha"])[..., :3, 3]


def _lagrange_tol(knots: torch.Tensor, x: torch.Tensor, derivative: bool = False) -> float:
    """Two evaluations of a sum over the basis at ``x``: each ℓ_j is a product of 2(n-1)
    roundings (its derivative a sum of n-1 such products), summed over n, on the scale
    Σ_j |ℓ_j(x)| (which grows fast outside the knots)."""
    n = knots.numel()
    values = lagrange_basis(knots, x, derivative=derivative).abs().sum(-1)
    return numerics.roundoff(float(values.max()), ops=3 * n * n)


def _poly_tol(s: torch.Tensor, coef: torch.Tensor) -> float:
    """Rounding of ``_poly``: Higham's bound on the polynomial with |coefficients| at |s|
    (powers and the sum: ≤ 2·(a + b) + 2 roundings per term, terms summed)."""
    ops = 2 * (coef.shape[0] + coef.shape[1]) + coef.shape[0] * coef.shape[1]
    return numerics.roundoff(float(_poly(s.abs(), coef.abs()).max()), ops=ops)


def _poly(s: torch.Tensor, coef: torch.Tensor) -> torch.Tensor:
    """``Σ_ab coef[a, b, :] s1^a s2^b``: ``s (..., 2) -> (..., out)`` written out directly."""
    out = torch.zeros(s.shape[:-1] + (coef.shape[-1],), dtype=s.dtype)
    for a in range(coef.shape[0]):
        for b in range(coef.shape[1]):
            out = out + (s[..., 0] ** a * s[..., 1] ** b)[..., None] * coef[a, b]
    return out


# --------------------------------------------------------------------------- 1-D basis
@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_lagrange_basis_is_cardinal_and_a_partition_of_unity(n: int) -> None:
    knots = torch.sort(torch.rand(n, generator=_gen(n), dtype=F64) * 4 - 2).values
    at_knots = lagrange_basis(knots, knots)
    tol = _lagrange_tol(knots, knots)
    assert torch.allclose(at_knots, torch.eye(n, dtype=F64), rtol=0, atol=tol)
    x = torch.linspace(-4, 4, 41, dtype=F64)
    tol = _lagrange_tol(knots, x)
    assert torch.allclose(
        lagrange_basis(knots, x).sum(-1), torch.ones(41, dtype=F64), rtol=0, atol=tol
    )
    # The derivatives of a partition of unity sum to zero.
    tol = _lagrange_tol(knots, x, derivative=True)
    assert torch.allclose(
        lagrange_basis(knots, x, derivative=True).sum(-1),
        torch.zeros(41, dtype=F64),
        rtol=0,
        atol=tol,
    )


def test_lagrange_derivative_matches_autograd_also_at_the_knots() -> None:
    knots = torch.tensor([-1.0, 0.2, 0.7, 2.0], dtype=F64)
    x = torch.cat([knots, torch.linspace(-3, 3, 13, dtype=F64)])
    jac = torch.func.vmap(torch.func.jacrev(lambda t: lagrange_basis(knots, t[None])[0]))(x)
    tol = _lagrange_tol(knots, x, derivative=True)
    assert torch.allclose(lagrange_basis(knots, x, derivative=True), jac, rtol=0, atol=tol)


# --------------------------------------------------------------------------- interpolation
def test_reproduces_polynomials_of_degree_below_the_knot_counts_exactly() -> None:
    k1 = torch.tensor([-1.0, -0.3, 0.4, 1.2], dtype=F64)  # 4 knots: degree <= 3 along axis 1
    k2 = torch.tensor([0.0, 0.5, 2.0], dtype=F64)  # 3 knots: degree <= 2 along axis 2
    coef = torch.randn(4, 3, 2, generator=_gen(1), dtype=F64)
    psom = PSOM.from_function([k1, k2], lambda s: _poly(s, coef))
    s = (
        torch.rand(200, 2, generator=_gen(2), dtype=F64) * 6 - 3
    )  # inside and far outside the lattice
    ref = _poly(s, coef)
    # the node values' and the interpolant's rounding, carried far outside by |w(s)|, plus the
    # direct polynomial's own rounding
    tol = numerics.contraction(psom.features(s), psom.values.reshape(12, 2)) + _poly_tol(s, coef)
    assert torch.allclose(psom(s), ref, rtol=0, atol=tol)


def test_a_polynomial_of_too_high_degree_is_not_reproduced() -> None:
    k = torch.tensor([-1.0, 0.0, 1.0], dtype=F64)
    psom = PSOM.from_function([k, k], lambda s: s[..., :1] ** 3)
    s = torch.tensor([[0.5, 0.0], [2.0, 1.0]], dtype=F64)
    assert float((psom(s)[:, 0] - s[:, 0] ** 3).abs().max()) > 0.1


def test_interpolates_its_knots_exactly_in_c_order() -> None:
    knots = [
        torch.tensor([0.0, 1.0, 3.0], dtype=F64),
        torch.tensor([-2.0, 2.0], dtype=F64),
        torch.tensor([0.1, 0.2, 0.3, 0.5], dtype=F64),
    ]
    values = torch.randn(3, 2, 4, 5, generator=_gen(3), dtype=F64)
    psom = PSOM(knots, values)
    grid = PSOM.grid(knots)
    assert grid.shape == (3, 2, 4, 3)
    assert torch.equal(grid[2, 1, 3], torch.tensor([3.0, 2.0, 0.5], dtype=F64))  # axis 1 slowest
    tol = numerics.contraction(psom.features(grid), values.reshape(24, 5))
    assert torch.allclose(psom(grid), values, rtol=0, atol=tol)
    assert psom.lattice_shape == (3, 2, 4) and psom.num_nodes == 24 and psom.out_features == 5


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2)])
def test_forward_matches_dense_features_and_jacobian_matches_autograd(
    batch: tuple[int, ...],
) -> None:
    knots = [
        torch.tensor([0.0, 1.0, 2.5], dtype=F64),
        torch.tensor([-1.0, 0.0, 0.5, 1.0], dtype=F64),
    ]
    psom = PSOM(knots, torch.randn(3, 4, 3, generator=_gen(4), dtype=F64))
    s = torch.randn(*batch, 2, generator=_gen(5), dtype=F64)
    out = psom(s)
    assert out.shape == batch + (3,)
    dense = psom.features(s) @ psom.values.reshape(12, 3)
    assert torch.allclose(
        out, dense, rtol=0, atol=numerics.contraction(psom.features(s), psom.values.reshape(12, 3))
    )
    jac = psom.jacobian(s)
    assert jac.shape == batch + (3, 2)
    flat = s.reshape(-1, 2)
    ref = torch.func.vmap(torch.func.jacrev(lambda t: psom(t)))(flat).reshape(batch + (3, 2))
    dfeat = torch.func.vmap(torch.func.jacfwd(psom.features))(flat).movedim(-1, -2)
    tol = numerics.contraction(dfeat, psom.values.reshape(12, 3))
    assert torch.allclose(jac, ref, rtol=0, atol=tol)


def test_chunked_evaluation_matches_unchunked(monkeypatch: pytest.MonkeyPatch) -> None:
    import paper.psom as mod

    knots = [torch.linspace(-1, 1, 3, dtype=F64)] * 3
    psom = PSOM(knots, torch.randn(3, 3, 3, 2, generator=_gen(6), dtype=F64))
    s = torch.randn(50, 3, generator=_gen(7), dtype=F64)
    v, j = psom.forward_and_jacobian(s)
    monkeypatch.setattr(mod, "_CHUNK_ENTRIES", 100)  # a few rows per chunk
    v2, j2 = psom.forward_and_jacobian(s)
    net = psom.values.reshape(27, 2)
    dfeat = torch.func.vmap(torch.func.jacfwd(psom.features))(s).movedim(-1, -2)
    vtol, jtol = numerics.contraction(psom.features(s), net), numerics.contraction(dfeat, net)
    assert torch.allclose(v, v2, rtol=0, atol=vtol) and torch.allclose(j, j2, rtol=0, atol=jtol)


# --------------------------------------------------------------------------- fitting
def test_fit_lattice_from_one_sample_per_node_is_the_classic_psom() -> None:
    knots = [torch.linspace(0, 1, 3, dtype=F64), torch.linspace(-1, 1, 4, dtype=F64)]
    vals = torch.randn(3, 4, 2, generator=_gen(8), dtype=F64)
    psom = PSOM(knots, torch.zeros(3, 4, 2, dtype=F64))
    report = psom.fit_lattice(PSOM.grid(knots).reshape(-1, 2), vals.reshape(-1, 2))
    assert report.rank == 12
    # the interpolation system at the nodes is the identity: κ = 1 on values of this size
    tol = numerics.lstsq(report.condition_number, float(vals.abs().max()))
    assert torch.allclose(psom.values, vals, rtol=0, atol=tol)


def test_fit_lattice_least_squares_recovers_a_representable_polynomial() -> None:
    k = torch.tensor([-1.0, 0.0, 1.0], dtype=F64)
    coef = torch.randn(3, 3, 3, generator=_gen(9), dtype=F64)
    s = torch.rand(60, 2, generator=_gen(10), dtype=F64) * 2 - 1
    psom = PSOM([k, k], torch.zeros(3, 3, 3, dtype=F64))
    report = psom.fit_lattice(s, _poly(s, coef))
    t = torch.randn(30, 2, generator=_gen(11), dtype=F64) * 2
    # the zero-residual fit's forward error at t (outside [-1, 1]²: |w(t)| grows) plus the
    # direct polynomial's own rounding
    net = psom.values.reshape(9, 3)
    tol = numerics.fit_error(report.condition_number, psom.features(t), net) + _poly_tol(t, coef)
    assert torch.allclose(psom(t), _poly(t, coef), rtol=0, atol=tol)
    psom.fit_lattice(s, _poly(s, coef), ridge="auto")  # the ridge modes are accepted
    with pytest.raises(ValueError, match="target"):
        psom.fit_lattice(s, torch.zeros(60, 2, dtype=F64))
    with pytest.raises(ValueError, match="samples"):
        psom.fit_lattice(s[:10], _poly(s, coef))


# --------------------------------------------------------------------------- completion
def test_inverse_completion_recovers_theta_on_the_torus() -> None:
    """x -> θ by minimisation: the PSOM's own manifold points map back to their parameters."""
    k = torch.linspace(0.0, math.radians(160), 5, dtype=F64)
    psom = PSOM.from_function([k, k], _torus)
    theta = torch.rand(64, 2, generator=_gen(12), dtype=F64) * math.radians(150) + math.radians(5)
    x = psom(theta)
    comp = psom.complete(x, torch.ones(3, dtype=torch.bool))
    assert isinstance(comp, PSOMCompletion)
    assert bool(comp.converged.all())
    assert float((comp.s - theta).abs().max()) < 1e-8
    assert float(comp.residual.max()) < 1e-10
    # and the PSOM interpolates the true torus well inside its lattice (< 1 mm)
    assert float((x - _torus(theta)).norm(dim=-1).max()) < 1e-3


def test_completion_with_angle_components_known_is_the_forward_map() -> None:
    """Reference vectors [θ, x]: completing from θ gives w(θ) when the node angles are exact."""
    k = torch.linspace(0.0, math.radians(160), 5, dtype=F64)
    grid = PSOM.grid([k, k]).reshape(-1, 2)
    vals = torch.cat([grid, _torus(grid)], -1).reshape(5, 5, 5)
    psom = PSOM([k, k], vals)
    theta = torch.rand(3, 7, 2, generator=_gen(13), dtype=F64) * math.radians(200) - math.radians(
        20
    )
    x = torch.cat([theta, torch.full(theta.shape[:-1] + (3,), float("nan"), dtype=F64)], -1)
    mask = torch.tensor([True, True, False, False, False])
    comp = psom.complete(x, mask)  # the unknown components may hold NaN
    assert comp.value.shape == (3, 7, 5) and comp.s.shape == (3, 7, 2)
    assert torch.allclose(comp.s, theta, atol=1e-10)
    assert torch.allclose(comp.value[..., 2:], PSOM([k, k], vals[..., 2:])(theta), atol=1e-9)
    nodes = psom.best_node(x, mask)
    assert nodes.shape == (3, 7, 2)
    assert bool(torch.isin(nodes, k).all())


def test_bad_input_raises_value_error() -> None:
    k = torch.tensor([0.0, 1.0], dtype=F64)
    with pytest.raises(ValueError, match="distinct"):
        PSOM([torch.tensor([0.0, 0.0], dtype=F64)], torch.zeros(2, 1, dtype=F64))
    with pytest.raises(ValueError, match="axis 0 has 3 entries"):
        PSOM([k], torch.zeros(3, 1, dtype=F64))
    with pytest.raises(ValueError, match="values: expected shape"):
        PSOM([k, k], torch.zeros(2, 1, dtype=F64))
    with pytest.raises(ValueError, match="at least one"):
        PSOM([], torch.zeros(1, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        PSOM([k], torch.tensor([[0.0], [float("nan")]], dtype=F64))
    psom = PSOM([k, k], torch.zeros(2, 2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        psom(torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        psom(torch.tensor([[0.0, float("nan")]], dtype=F64))
    with pytest.raises(ValueError, match="mask"):
        psom.complete(torch.zeros(3, dtype=F64), torch.ones(3))  # not bool
    with pytest.raises(ValueError, match="at least one"):
        psom.complete(torch.zeros(3, dtype=F64), torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="max_iter"):
        psom.complete(torch.zeros(3, dtype=F64), torch.ones(3, dtype=torch.bool), max_iter=-1)
    with pytest.raises(ValueError, match="tol"):
        psom.complete(torch.zeros(3, dtype=F64), torch.ones(3, dtype=torch.bool), tol=0.0)
    with pytest.raises(ValueError, match="s0"):
        psom.complete(
            torch.zeros(2, 3, dtype=F64), torch.ones(3, dtype=torch.bool), s0=torch.zeros(3, 2)
        )
    with pytest.raises(TypeError):
        psom(torch.zeros(4, 2, dtype=torch.int64))


def test_completion_from_a_given_start_and_with_zero_iterations() -> None:
    k = torch.linspace(-1.0, 1.0, 3, dtype=F64)
    coef = torch.zeros(3, 3, 2, dtype=F64)
    coef[1, 0, 0] = coef[0, 1, 1] = 1.0  # w(s) = s + 0.2 s1 s2 on both outputs
    coef[1, 1] = 0.2
    psom = PSOM.from_function([k, k], lambda s: _poly(s, coef))
    target = torch.tensor([[0.3, -0.4], [0.9, 0.8]], dtype=F64)
    x = psom(target)
    start = torch.zeros(2, 2, dtype=F64)
    none = psom.complete(x, torch.ones(2, dtype=torch.bool), s0=start, max_iter=0)
    assert none.iterations == 0 and torch.equal(none.s, start)
    comp = psom.complete(x, torch.ones(2, dtype=torch.bool), s0=start)
    assert torch.allclose(comp.s, target, atol=1e-10) and bool(comp.converged.all())
