"""Bearing tilt under gravity (``geometric + compliance + tilt``) against an independent chain.

The ground truth is a plain float64 product ``Y · Π_k O'_k Rot(a_k, θ'_k) exp(e_k M⊥_k) · T_end
· X`` built here from ``so3.exp`` and cross products (no tensor-train cores, no lever code):
``θ' = θ + c ⊙ τ`` with ``τ_k = a_k · ((p - o_k) × g)`` and ``M⊥_k`` the part of the moment
``(p - o_k) × g`` perpendicular to joint ``k``'s axis, in its frame after the motion; ``p`` is the
load point on the nominal chain.
"""

from __future__ import annotations

import pytest
import torch

from kbmap_torch import DampedLeastSquaresIK, so3
from kbmap_torch.calibration import (
    Calibration,
    CompliantChain,
    GravityLever,
    calibrate,
    chain_model,
    fit_chain,
    make_rigid,
)
from kbmap_torch.calibration.geometric import _Problem
from kbmap_torch.robots import load
from kbmap_torch.tensor_train import chain_geometry

F64 = torch.float64
GRAV = torch.tensor([0.0, 0.0, -1.0], dtype=F64)


def _rigid(g: torch.Generator, rot: float, trans: float) -> torch.Tensor:
    return make_rigid(
        so3.exp(rot * torch.randn(3, generator=g, dtype=F64)),
        trans * torch.randn(3, generator=g, dtype=F64),
    )


class TiltTruth:
    """A perturbed UR5 with joint compliance and bearing tilt, seen from a random frame."""

    def __init__(self, seed: int = 0, tilt_scale: float = 0.03) -> None:
        self.robot = load("ur5")
        self.geom = chain_geometry(self.robot)
        g = torch.Generator().manual_seed(seed)
        d = self.geom.n_joints
        tw = 2e-3 * torch.randn(d, 6, generator=g, dtype=F64)
        self.origins = self.geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
        self.y = _rigid(g, 1.0, 1.0)
        self.x = _rigid(g, 0.3, 0.1)
        self.point = self.x[:3, 3].clone()  # the load point: the tool origin
        self.c = 0.02 * torch.randn(d, generator=g, dtype=F64)
        self.e = tilt_scale * torch.randn(d, generator=g, dtype=F64)
        self.gen = g

    def _fk(self, theta: torch.Tensor, origins: torch.Tensor, tilts: torch.Tensor | None):
        m = theta.shape[0]
        t = torch.eye(4, dtype=F64).expand(m, 4, 4)
        after = []
        for k in range(self.geom.n_joints):
            rot = make_rigid(so3.exp(self.geom.axes[k] * theta[:, k : k + 1]), torch.zeros(m, 3))
            t = t @ origins[k] @ rot
            if tilts is not None:
                t = t @ make_rigid(so3.exp(tilts[:, k]), torch.zeros(m, 3, dtype=F64))
            after.append(t)
        return t @ self.geom.end, after

    def loads(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``τ (m, d)`` and ``M⊥ (m, d, 3)`` on the nominal chain, computed directly."""
        end, after = self._fk(theta, self.geom.origins, None)
        p = end[:, :3, :3] @ self.point + end[:, :3, 3]
        taus, perps = [], []
        for k, f in enumerate(after):
            mom = torch.linalg.cross(p - f[:, :3, 3], GRAV.expand_as(p))
            a = self.geom.axes[k] / self.geom.axes[k].norm()
            taus.append(((f[:, :3, :3] @ a) * mom).sum(-1))
            local = (f[:, :3, :3].mT @ mom[..., None])[..., 0]
            perps.append(local - (local @ a)[:, None] * a)
        return torch.stack(taus, 1), torch.stack(perps, 1)

    def theta(self, n: int) -> torch.Tensor:
        lo, hi = self.robot.limits
        return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=self.gen, dtype=F64)

    def measure(self, theta: torch.Tensor, noise: float = 0.0) -> torch.Tensor:
        """``(m, 4, 4)`` poses of the tool in the measurement frame."""
        tau, perp = self.loads(theta)
        end, _ = self._fk(theta + self.c * tau, self.origins, perp * self.e[:, None])
        out = self.y @ end @ self.x
        if noise:
            m = theta.shape[0]
            out[:, :3, 3] += noise * torch.randn(m, 3, generator=self.gen, dtype=F64)
            rot = so3.exp(noise * torch.randn(m, 3, generator=self.gen, dtype=F64))
            out[:, :3, :3] = out[:, :3, :3] @ rot
        return out


def test_lever_and_tilt_moments_match_the_direct_computation() -> None:
    tr = TiltTruth(1)
    th = tr.theta(30)
    lever = GravityLever(tr.geom, tr.point)
    tau, perp = tr.loads(th)
    assert (lever(th) - tau).abs().max() < 1e-12
    assert (lever.tilt_moments(th) - perp).abs().max() < 1e-12
    # the bending moment is perpendicular to the axis, and not zero
    axes = tr.geom.axes / tr.geom.axes.norm(dim=1, keepdim=True)
    assert float((perp * axes).sum(-1).abs().max()) < 1e-12
    assert float(perp.norm(dim=-1).max()) > 0.1


@pytest.mark.parametrize("name", ["ur5", "stanford"])  # stanford: a prismatic joint
@pytest.mark.parametrize("form", ["pose", "points"])
def test_analytic_jacobian_with_tilt_matches_autograd(name: str, form: str) -> None:
    g = torch.Generator().manual_seed(3)
    robot = load(name)
    geom = chain_geometry(robot)
    lo, hi = robot.limits
    th = lo + (hi - lo) * torch.rand(12, lo.numel(), generator=g, dtype=F64)
    lever = GravityLever(geom, torch.tensor([0.01, 0.02, 0.1], dtype=F64))
    if form == "pose":
        y = torch.stack([_rigid(g, 1.0, 0.5) for _ in range(12)])
        tool0 = _rigid(g, 0.1, 0.1)
    else:
        y = torch.randn(12, 2, 3, generator=g, dtype=F64)
        tool0 = torch.randn(2, 3, generator=g, dtype=F64)
    prob = _Problem(
        geom,
        th,
        y,
        form,
        base0=_rigid(g, 1.0, 0.5),
        tool0=tool0,
        fit_base=True,
        twists="full",
        lever=lever,
        ridge=1e-3,
        weights=None,
        rot_length=0.6,
        tilt=True,
    )
    x = 0.1 * torch.randn(prob.n, generator=g, dtype=F64)
    r, jac = prob.residual_and_jacobian(x)
    assert jac is not None and jac.shape == (r.numel(), prob.n)
    assert (jac - prob.residual_jacobian_reference(x)).abs().max() < 1e-12
    # the tilt compliances are penalised like the compliances
    assert (r[-prob.pen_idx.numel() :] - 1e-3**0.5 * x[prob.pen_idx]).abs().max() == 0


def test_fit_chain_with_tilt_reproduces_a_tilted_chain_exactly() -> None:
    """Noise-free poses of the independent tilted chain: the fit and its model are exact."""
    tr = TiltTruth(2)
    th, th_test = tr.theta(80), tr.theta(40)
    y = tr.measure(th)
    lever = GravityLever(tr.geom, tr.point)
    fit = fit_chain(
        tr.geom,
        th,
        y,
        "pose",
        base0=tr.y @ _rigid(tr.gen, 0.01, 0.01),
        tool0=tr.x @ _rigid(tr.gen, 0.01, 0.01),
        lever=lever,
        tilt=True,
        iterations=200,
    )
    assert fit.tilt is not None and (fit.tilt - tr.e).abs().max() < 1e-6
    model = chain_model(tr.geom, fit)
    assert isinstance(model, CompliantChain) and model.out_features == 12
    want = tr.measure(th_test)
    with torch.no_grad():
        out = model(th_test)
    assert (out[:, :3] - want[:, :3, 3]).abs().max() < 1e-9
    assert (out[:, 3:].reshape(-1, 3, 3) - want[:, :3, :3]).abs().max() < 1e-9
    # without the tilt the same data cannot be fitted exactly
    plain = fit_chain(tr.geom, th, y, "pose", base0=tr.y, tool0=tr.x, lever=lever, iterations=200)
    assert plain.objective > 1e3 * fit.objective
    with pytest.raises(ValueError, match="tilt=True needs a lever"):
        fit_chain(tr.geom, th, y, "pose", base0=tr.y, tool0=tr.x, tilt=True)


def test_compliant_chain_jacobian_and_points_layout() -> None:
    tr = TiltTruth(4)
    th = tr.theta(20)
    pts = 0.1 * torch.randn(3, 3, generator=tr.gen, dtype=F64)
    tau, perp = tr.loads(th)
    end, _ = tr._fk(th + tr.c * tau, tr.origins, perp * tr.e[:, None])
    want = torch.einsum("mij,nj->mni", (tr.y @ end)[:, :3, :3], pts) + (tr.y @ end)[:, None, :3, 3]
    lever = GravityLever(tr.geom, tr.point)
    fit = fit_chain(
        tr.geom, th, want, "points", base0=tr.y, tool0=pts, lever=lever, tilt=True, iterations=0
    )
    # zero iterations: a model of the start values; set the true compliances by hand
    model = chain_model(tr.geom, fit)
    assert isinstance(model, CompliantChain)
    model.compliance.copy_(tr.c)
    model.tilt.copy_(tr.e)
    model.origins.copy_(tr.origins)
    with torch.no_grad():
        assert (model(th).reshape(-1, 3, 3) - want).abs().max() < 1e-12
    f, jac = model.forward_and_jacobian(th[:5])
    h = 1e-6
    eye = torch.eye(6, dtype=F64)
    fd = torch.stack(
        [(model(th[:5] + h * eye[k]) - model(th[:5] - h * eye[k])) / (2 * h) for k in range(6)],
        -1,
    )
    assert jac.shape == (5, 9, 6) and (jac - fd).abs().max() < 1e-7
    assert (f - model(th[:5])).abs().max() == 0


def test_calibrate_chooses_the_tilt_model_and_recovers_held_out_poses(tmp_path) -> None:
    tr = TiltTruth(5, tilt_scale=0.05)
    th, th_v, th_test = tr.theta(120), tr.theta(60), tr.theta(60)
    noise = 5e-5
    methods = ("geometric + compliance", "geometric + compliance + tilt")
    kw = {"validation": (th_v, tr.measure(th_v, noise)), "methods": methods}
    y = tr.measure(th, noise)
    cal = calibrate(tr.robot, th, y, **kw)
    assert cal.method == "geometric + compliance + tilt"
    assert isinstance(cal.model, CompliantChain)
    scores = {c.name: c.score for c in cal.candidates}
    assert scores[methods[1]] < 0.5 * scores[methods[0]]
    err = cal.errors(th_test, tr.measure(th_test))
    assert err["position_rmse_mm"] < 0.2 and err["rotation_mean_deg"] < 0.01
    # same seed, same result up to round-off (BLAS kernels may depend on memory alignment):
    # two Levenberg-Marquardt runs that differ in round-off stop within the step tolerance
    # 1e-12 (1 + |x|) of each other (|x| < 1 here), which moves a prediction by at most the
    # reach (< 2 m) times that: 4e-12 m, rounded up to 1e-11
    again = calibrate(tr.robot, th, y, **kw)
    assert torch.allclose(again.predict(th_test), cal.predict(th_test), rtol=0, atol=1e-11)
    path = tmp_path / "tilt.pt"
    cal.save(path)
    back = Calibration.load(path)
    assert isinstance(back.model, CompliantChain)
    assert torch.equal(back.predict(th_test), cal.predict(th_test))
    assert str(back) == str(cal)
    # IK on the calibrated model reaches targets given in the measurement frame: the real
    # (tilted) robot at the solution is at the measured target
    goal = tr.theta(6)
    targets = tr.measure(goal)
    ik = DampedLeastSquaresIK(cal.model, joint_limits=tr.robot.limits, pos_tol=1e-5)
    res = ik.solve(targets)
    assert bool(res.converged.all())
    reached = tr.measure(res.q)
    assert float((reached[:, :3, 3] - targets[:, :3, 3]).norm(dim=-1).max()) < 3e-4
