"""The closed-form numpy / torch kinematics of the calibrated models (issue 27, item 1).

``TensorTrainKBMap``, ``CompliantModel`` and ``CompliantChain`` offer ``numpy_kinematics()``
(the IK's small-route capability) and route small CPU batches without autograd through it.
Every implementation is checked in float64 against an independent reference and against
central differences, inside the joint range and far outside it:

* the tensor train: the torch batch-last sweep (``_evaluate_fast``, taken with autograd on);
* the lever and the compliant chain: a plain product of rigid transforms built here
  (Rodrigues rotations, ``torch.linalg.matrix_exp`` tilts, cross products; no cores, no
  lever code), its Jacobian by forward-mode autograd through that product;
* ``J_l`` / ``exp`` of the tilt: mpmath at 40 digits.

Tolerances: ``tests/numerics.py`` (``roundoff`` on the size of the terms summed;
``central_difference`` for the finite differences).
"""

from __future__ import annotations

import math

import mpmath
import numerics
import numpy as np
import pytest
import torch

from kbmap_torch.calibration import ChainFit, CompliantChain, CompliantModel, GravityLever
from kbmap_torch.robots import load
from kbmap_torch.so3 import exp_array
from kbmap_torch.tensor_train import SMALL_BATCH, TensorTrainKBMap, chain_geometry, numpy_route

F64 = torch.float64
LEVI = np.zeros((3, 3, 3))  # LEVI[m] = [e_m]×
for _m, _x, _y in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    LEVI[_m, _y, _x], LEVI[_m, _x, _y] = 1.0, -1.0
GRAV = torch.tensor([0.0, 0.0, -1.0], dtype=F64)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def configs(robot, n: int, spread: float, seed: int) -> torch.Tensor:
    """``spread = 1``: uniform in the limits; larger: a box ``spread`` times as wide around
    their centre (far outside the measured region)."""
    lo, hi = robot.limits
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    u = 2 * torch.rand(n, lo.numel(), generator=gen(seed), dtype=F64) - 1
    return mid + spread * half * u


def torch_path(model, th: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's torch path (an autograd graph to record keeps it off the numpy route)."""
    with torch.enable_grad():
        f, j = model.forward_and_jacobian(th.clone().requires_grad_(True))
    return f.detach(), j.detach()


def central(fn, q: np.ndarray, h: float) -> np.ndarray:
    """``(B, out, d)`` central differences of ``fn: (B, d) -> (B, out)``."""
    cols = []
    for k in range(q.shape[1]):
        e = np.zeros_like(q)
        e[:, k] = h
        cols.append((fn(q + e) - fn(q - e)) / (2 * h))
    return np.stack(cols, -1)


# ----------------------------------------------------------------------------- tensor train
def random_tt(codes: str, out: int, layout: str, rank: int, seed: int) -> TensorTrainKBMap:
    pri = codes.count("P")
    m = TensorTrainKBMap(
        codes,
        out,
        rank=rank,
        layout=layout,
        prismatic_limits=[(-0.2, 0.5)] * pri or None,
        dtype=F64,
    )
    g = gen(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=F64) * 0.6)
    return m


def tt_scale(model: TensorTrainKBMap, th: torch.Tensor) -> float:
    """The size of the terms the train's product sums at ``th``: ``|L| Π_k |C_k| |R|`` with
    ``|C_k| ≤ Σ_j |φ_j| |G_k[j]|`` (``|φ|`` the largest feature magnitude over the rows:
    1 for cos / sin, ``|s|`` for a prismatic joint, > 1 outside its limits)."""
    m = model.left.detach().abs()
    pri = 0
    for k, core in enumerate(model.cores):
        if model.joint_types[k] == "prismatic":
            lo, hi = model.prismatic_limits[pri]
            s = float(((th[:, k] - (lo + hi) / 2) / ((hi - lo) / 2)).abs().max())
            feat = torch.tensor([1.0, max(s, 1.0)], dtype=F64)
            pri += 1
        else:
            feat = torch.ones(3, dtype=F64)
        m = m @ (feat[:, None, None] * core.detach().abs()).sum(0)
    return float((m @ model.right.detach().abs()).max())


TT_CASES = [
    ("panda pose", None, 1),
    ("RPRRP vector r5", ("RPRRP", 3, "vector", 5), 2),
    ("RRPR points r4", ("RRPR", 9, "points", 4), 3),
    ("RRRRRR pose r6", ("RRRRRR", 12, "pose", 6), 4),
]


def _tt(case) -> TensorTrainKBMap:
    if case is None:
        return TensorTrainKBMap.from_robot(load("panda"), "pose", dtype=F64)
    return random_tt(*case, seed=7)


@pytest.mark.parametrize("name,case,seed", TT_CASES, ids=[c[0] for c in TT_CASES])
@pytest.mark.parametrize("spread", [1.0, 20.0])
def test_tt_numpy_kinematics_equals_the_torch_path(name, case, seed, spread) -> None:
    model = _tt(case)
    d = model.n_joints
    g = gen(seed)
    th = (2 * torch.rand(40, d, generator=g, dtype=F64) - 1) * math.pi * spread
    for k, t in enumerate(model.joint_types):
        if t == "prismatic":
            th[:, k] = 0.15 + 0.35 * spread * (2 * torch.rand(40, generator=g, dtype=F64) - 1)
    f_ref, j_ref = torch_path(model, th)
    tol = numerics.roundoff(tt_scale(model, th), ops=8 * (d + 1) * model.rank)
    nk = model.numpy_kinematics()
    assert nk is not None and nk.dtype == np.float64
    assert (nk.n_joints, nk.out_features) == (d, model.out_features)
    q = th.numpy()
    assert nk.valid(q)
    f, j = nk.evaluate(q, True)
    assert f.shape == (40, model.out_features) and j.shape == (40, model.out_features, d)
    assert np.abs(f - f_ref.numpy()).max() <= tol
    assert np.abs(j - j_ref.numpy()).max() <= tol
    f_only, none = nk.evaluate(q[:3], False)
    assert none is None and np.abs(f_only - f_ref[:3].numpy()).max() <= tol
    for b in (0, 17):
        f1, jt = nk.evaluate_one(q[b])
        assert f1.shape == (model.out_features,) and jt.shape == (d, model.out_features)
        assert np.abs(f1 - f_ref[b].numpy()).max() <= tol
        assert np.abs(jt.T - j_ref[b].numpy()).max() <= tol
    # central differences of the numpy value: h²/6 |f'''| (≤ the terms' size: each
    # derivative of cos / sin is bounded by 1, a prismatic feature is affine) + rounding / h
    h = 1e-5
    fd = central(lambda x: nk.evaluate(x, False)[0], q[:8], h)
    scale = tt_scale(model, th)
    bound = numerics.central_difference(scale, scale, h, ops=8 * (d + 1) * model.rank)
    assert np.abs(fd - j[:8]).max() <= bound


def test_tt_small_batches_route_through_numpy_by_one_rule() -> None:
    model = _tt(None)
    th = configs(load("panda"), SMALL_BATCH + 1, 1.0, 5)
    ref_f, ref_j = torch_path(model, th)
    with torch.no_grad():
        for b in (1, SMALL_BATCH):
            assert numpy_route(th[:b], model.left, 7, model.parameters())
            f, j = model.forward_and_jacobian(th[:b])
            tol = numerics.roundoff(tt_scale(model, th), ops=8 * 8 * 4)
            assert (f - ref_f[:b]).abs().max() <= tol and (j - ref_j[:b]).abs().max() <= tol
            assert (model(th[:b]) - ref_f[:b]).abs().max() <= tol
        assert not numpy_route(th, model.left, 7)  # a batch above SMALL_BATCH
        assert not numpy_route(th[:2].float(), model.left, 7)  # another dtype
        assert not numpy_route(th[0], model.left, 7)  # not (B, d)
        # invalid input leaves the route: the torch path's error names it
        bad = th[:2].clone()
        bad[1, 3] = math.nan
        assert not model.numpy_kinematics().valid(bad.numpy())  # type: ignore[union-attr]
        with pytest.raises(ValueError, match="theta"):
            model(bad)
    # with an autograd graph to record: the torch path (a differentiable result)
    assert not numpy_route(th[:2], model.left, 7, model.parameters())
    assert model(th[:2]).requires_grad
    # every write to the parameters is seen (in place, and through .data, which bumps no
    # version counter), by the module and by a snapshot taken before
    nk = model.numpy_kinematics()
    assert nk is not None
    with torch.no_grad():
        model.cores[3].mul_(1.5)
        model.right.data[0, 0] += 0.25
        ref = torch_path(model, th[:2])[0]
        assert (model(th[:2]) - ref).abs().max() <= 1e-12
    assert np.abs(nk.evaluate(th[:2].numpy(), False)[0] - ref.numpy()).max() <= 1e-12
    # a dtype change: a new snapshot in the new dtype
    model32 = _tt(None).float()
    nk32 = model32.numpy_kinematics()
    assert nk32 is not None and nk32.dtype == np.float32
    f32, j32 = nk32.evaluate(th[:3].float().numpy(), True)
    assert f32.dtype == np.float32 and j32 is not None and j32.dtype == np.float32
    ref32 = model.__class__.from_robot(load("panda"), "pose", dtype=F64)
    tol32 = numerics.roundoff(tt_scale(ref32, th), ops=8 * 8 * 4, dtype=torch.float32)
    assert np.abs(f32 - torch_path(ref32, th[:3])[0].numpy()).max() <= tol32


# ----------------------------------------------------------------------------- the lever
def _homog(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """``(m, 3, 3)``, ``(m, 3)`` -> ``(m, 4, 4)`` (out of place: vmap / forward-mode AD)."""
    row = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(rot.shape[0], 1, 4)
    return torch.cat([torch.cat([rot, trans[..., None]], -1), row], -2)


def _rot(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' ``Rot(a, θ)`` for a unit axis, ``angle (m,)`` -> ``(m, 4, 4)``."""
    k = skew(axis / axis.norm())
    c, s = torch.cos(angle)[:, None, None], torch.sin(angle)[:, None, None]
    rot = torch.eye(3, dtype=F64) + s * k + (1 - c) * (k @ k)
    return _homog(rot, torch.zeros_like(rot[:, 0]))


def _trans(axis: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(3, dtype=F64).expand(u.shape[0], 3, 3)
    return _homog(eye, u[:, None] * axis)


def skew(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _fk(geom, origins, th, tilts=None, scale=None):
    """Frames after each joint ``[(m, 4, 4)]`` and the end transform of a plain product."""
    m = th.shape[0]
    t = torch.eye(4, dtype=F64).expand(m, 4, 4)
    after = []
    j = 0
    for k, kind in enumerate(geom.joint_types):
        if kind == "prismatic":
            s = 1.0 if scale is None else 1.0 + scale[j]
            j += 1
            t = t @ origins[k] @ _trans(geom.axes[k], s * th[:, k])
        else:
            t = t @ origins[k] @ _rot(geom.axes[k], th[:, k])
        if tilts is not None:
            rt = torch.linalg.matrix_exp(skew(tilts[:, k]))
            t = t @ _homog(rt, torch.zeros_like(rt[:, 0]))
        after.append(t)
    return after, t @ geom.end


def lever_reference(geom, point, th):
    """``τ (m, d)`` and ``M⊥ (m, d, 3)`` directly (module docstring of ``compliance``)."""
    after, end = _fk(geom, geom.origins, th)
    p = end[:, :3, :3] @ point + end[:, :3, 3]
    taus, perps = [], []
    for k, f in enumerate(after):
        if geom.joint_types[k] == "prismatic":
            taus.append(torch.zeros_like(th[:, 0]))
            perps.append(torch.zeros_like(p))
            continue
        mom = torch.linalg.cross(p - f[:, :3, 3], GRAV.expand_as(p))
        taus.append(((f[:, :3, :3] @ geom.axes[k]) * mom).sum(-1))
        a = geom.axes[k] / geom.axes[k].norm()
        local = (f[:, :3, :3].mT @ mom[..., None])[..., 0]
        perps.append(local - (local @ a)[:, None] * a)
    return torch.stack(taus, 1), torch.stack(perps, 1)


def reach(geom) -> float:
    """``1 + Σ |translations|``: the size of a chain product's entries (metres)."""
    return 1.0 + float(geom.origins[:, :3, 3].norm(dim=-1).sum() + geom.end[:3, 3].norm())


@pytest.mark.parametrize("name", ["panda", "stanford"])  # stanford: a prismatic joint
@pytest.mark.parametrize("spread", [1.0, 15.0])
def test_lever_terms_equal_the_direct_computation_and_its_autograd(name, spread) -> None:
    robot = load(name)
    geom = chain_geometry(robot)
    point = torch.tensor([0.03, -0.02, 0.12], dtype=F64)
    lever = GravityLever(geom, point)
    th = configs(robot, 25, spread, 11)
    tau, dtau, v, dv = lever.terms(th, jacobian=True, moments=True)
    ref_tau, ref_v = lever_reference(geom, point, th)
    d = geom.n_joints

    def both(t):
        a, b = lever_reference(geom, point, t[None])
        return torch.cat([a[0], b[0].reshape(-1)])

    jac = torch.func.vmap(torch.func.jacfwd(both))(th)  # (m, d + 3 d, d)
    r = reach(geom) + float(th.abs().max()) * robot.joint_types.count("prismatic")
    tol = numerics.roundoff(r * r, ops=16 * (d + 2))
    assert (tau - ref_tau).abs().max() <= tol and (v - ref_v).abs().max() <= tol
    assert (dtau - jac[:, :d]).abs().max() <= tol
    assert (dv - jac[:, d:].reshape(-1, d, 3, d).permute(0, 1, 3, 2)).abs().max() <= tol
    assert float(dtau.abs().max()) > 0.1 and float(dv.abs().max()) > 0.1  # not trivial
    # numpy: the same closed form
    from kbmap_torch.calibration._kinematics import lever_terms

    n_tau, n_dtau, n_v, n_dv = lever_terms(np, lever.numpy_constants(), th.numpy(), True, True)
    assert np.abs(n_tau - tau.numpy()).max() <= tol and np.abs(n_dv - dv.numpy()).max() <= tol
    assert np.abs(n_dtau - dtau.numpy()).max() <= tol and np.abs(n_v - v.numpy()).max() <= tol
    # the forward / tilt_moments entry points are the same terms
    assert (lever(th) - tau).abs().max() == 0 and (lever.tilt_moments(th) - v).abs().max() == 0


@pytest.mark.parametrize("norm", [0.0, 1e-12, 3e-7, 1e-3, 0.05, 0.7, 2.5])
def test_rodrigues_and_left_jacobian_against_mpmath(norm) -> None:
    mpmath.mp.dps = 40
    direction = np.array([0.48, -0.6, 0.64])
    w = norm * direction / np.linalg.norm(direction)

    def exp_mp(x):
        t = mpmath.sqrt(sum(c * c for c in x))
        k = mpmath.matrix([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
        if t == 0:
            return mpmath.eye(3)
        return mpmath.eye(3) + (mpmath.sin(t) / t) * k + ((1 - mpmath.cos(t)) / t**2) * k * k

    x = [mpmath.mpf(float(c)) for c in w]
    ref = np.array(exp_mp(x).tolist(), dtype=float)
    rot, jl = exp_array(w, True)
    tol = numerics.roundoff(1.0, ops=12)
    assert np.abs(rot - ref).max() <= tol
    # d exp / d w_c = [J_l e_c]× exp(w): against mpmath's central difference (step 1e-20)
    h = mpmath.mpf("1e-20")
    for c in range(3):
        xp, xm = list(x), list(x)
        xp[c] += h
        xm[c] -= h
        dref = np.array(((exp_mp(xp) - exp_mp(xm)) / (2 * h)).tolist(), dtype=float)
        ours = np.einsum("m,myz,zw->yw", jl[:, c], LEVI, rot)
        assert np.abs(ours - dref).max() <= tol
    # torch: the same formulas, finite gradients at 0 (autograd through the tilt)
    wt = torch.tensor(w, requires_grad=True)
    rt, _ = exp_array(wt)
    (g,) = torch.autograd.grad(rt.sum(), wt)
    assert torch.isfinite(g).all() and np.abs(rt.detach().numpy() - ref).max() <= tol


# ----------------------------------------------------------------------------- compliant models
def _fit(geom, form: str, seed: int, tilt: bool) -> ChainFit:
    """A calibrated chain with exaggerated compliance and tilt (their terms well above
    round-off), a random measurement frame and tool."""
    from kbmap_torch import so3
    from kbmap_torch.calibration import make_rigid

    g = gen(seed)
    d = geom.n_joints
    tw = 5e-3 * torch.randn(d, 6, generator=g, dtype=F64)
    origins = geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
    base = make_rigid(
        so3.exp(torch.randn(3, generator=g, dtype=F64)), torch.randn(3, generator=g, dtype=F64)
    )
    if form == "pose":
        tool = make_rigid(
            so3.exp(0.3 * torch.randn(3, generator=g, dtype=F64)),
            0.1 * torch.randn(3, generator=g, dtype=F64),
        )
        point = tool[:3, 3]
    else:
        tool = 0.1 * torch.randn(3, 3, generator=g, dtype=F64)
        point = tool.mean(0)
    n_pri = geom.joint_types.count("prismatic")
    return ChainFit(
        form=form,
        twists="full",
        origins=origins,
        joint_twists=tw,
        prismatic_scale=0.01 * torch.randn(n_pri, generator=g, dtype=F64),
        compliance=0.05 * torch.randn(d, generator=g, dtype=F64),
        lever=GravityLever(geom, point),
        base=base,
        tool=tool,
        ridge=0.0,
        n_parameters=0,
        objective=0.0,
        x=torch.zeros(1, dtype=F64),
        tilt=0.05 * torch.randn(d, generator=g, dtype=F64) if tilt else None,
    )


def chain_reference(geom, fit: ChainFit, th: torch.Tensor) -> torch.Tensor:
    """``(m, out)`` of the compliant chain as a plain product (no cores, no lever code)."""
    tau, perp = lever_reference(geom, fit.lever.point, th)
    tilts = None if fit.tilt is None else perp * fit.tilt[:, None]
    _, end = _fk(geom, fit.origins, th + fit.compliance * tau, tilts, fit.prismatic_scale)
    m = fit.base @ end
    if fit.form == "pose":
        m = m @ fit.tool
        return torch.cat([m[:, :3, 3], m[:, :3, :3].reshape(-1, 9)], 1)
    pts = m[:, :3, :3] @ fit.tool.T + m[:, :3, 3:]
    return pts.transpose(1, 2).reshape(th.shape[0], -1)


@pytest.mark.parametrize("name", ["panda", "stanford"])
@pytest.mark.parametrize("form", ["pose", "points"])
@pytest.mark.parametrize("tilt", [True, False], ids=["CompliantChain", "CompliantModel"])
@pytest.mark.parametrize("spread", [1.0, 15.0])
def test_compliant_models_closed_form_against_the_plain_chain(name, form, tilt, spread) -> None:
    from kbmap_torch.calibration import chain_model

    robot = load(name)
    geom = chain_geometry(robot)
    fit = _fit(geom, form, 5, tilt)
    model = chain_model(geom, fit)
    assert isinstance(model, CompliantChain if tilt else CompliantModel)
    th = configs(robot, 20, spread, 13)
    d = geom.n_joints
    ref_f = chain_reference(geom, fit, th)
    ref_j = torch.func.vmap(torch.func.jacfwd(lambda t: chain_reference(geom, fit, t[None])[0]))(th)
    r = reach(geom) + float(th.abs().max()) * robot.joint_types.count("prismatic")
    base_r = float(fit.base[:3, 3].norm()) + 1.0
    gain = 1.0 + 0.2 * r * r  # |c|, |e| ≤ ~0.2 times the lever's and moments' size (r²)
    tol = numerics.roundoff(gain * (r + base_r), ops=24 * (d + 3))
    f_t, j_t = torch_path(model, th)
    assert (f_t - ref_f).abs().max() <= tol and (j_t - ref_j).abs().max() <= gain * tol
    nk = model.numpy_kinematics()
    assert nk is not None and nk.dtype == np.float64 and nk.n_joints == d
    assert nk.out_features == model.out_features == ref_f.shape[1]
    q = th.numpy()
    f_n, j_n = nk.evaluate(q, True)
    assert np.abs(f_n - ref_f.numpy()).max() <= tol
    assert np.abs(j_n - ref_j.numpy()).max() <= gain * tol
    f1, jt = nk.evaluate_one(q[4])
    assert np.abs(f1 - f_n[4]).max() <= tol and np.abs(jt.T - j_n[4]).max() <= gain * tol
    with torch.no_grad():  # the module's small-batch route: the same numbers
        f_s, j_s = model.forward_and_jacobian(th[:3])
        assert np.abs(j_s.numpy() - j_n[:3]).max() <= gain * tol
        assert np.abs(model(th[:3]).numpy() - f_n[:3]).max() <= tol
    assert float(np.abs(j_n).max()) > 0.1
    h = 1e-5
    fd = central(lambda x: nk.evaluate(x, False)[0], q[:6], h)
    bound = numerics.central_difference(
        gain * (r + base_r), gain**3 * (r + base_r), h, ops=24 * (d + 3)
    )
    assert np.abs(fd - j_n[:6]).max() <= bound


def test_compliant_model_without_numpy_inner_model_has_no_numpy_kinematics() -> None:
    geom = chain_geometry(load("panda"))
    fit = _fit(geom, "pose", 2, False)
    from kbmap_torch.calibration import chain_model

    model = chain_model(geom, fit)
    assert isinstance(model, CompliantModel)

    class Plain(torch.nn.Module):  # a forward model without the capability
        n_joints, out_features = 7, 12

    assert model.with_model(Plain()).numpy_kinematics() is None
