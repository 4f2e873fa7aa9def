"""TIAGo mocap data set (real measurements) and the calibration protocol on it.

The loader is checked against the facts stated in SOURCE.md and upstream's protocol document
(row counts, posture-group counts, marker distances, hashes). The protocol runs end to end
when ``example-robot-data`` (the nominal URDF) is installed, and is skipped otherwise.
"""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

import pytest
import torch

from kbmap_torch.datasets import load_tiago_mocap, tiago_mocap_sessions
from kbmap_torch.datasets import tiago_mocap as tm

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def _tiago_robot():
    from kbmap_torch.datasets.tiago_mocap import load_tiago_robot

    try:
        return load_tiago_robot()
    except FileNotFoundError:
        pytest.skip("example-robot-data (TIAGo URDF) is not installed")


# ----------------------------------------------------------------------------- loader
# (id, role, rows, repeated, new, out_of_range): SOURCE.md and upstream protocol doc sec. 4
SESSIONS = [
    ("2021-11-30-1544", "training", 37, 37, 0, 0),
    ("2021-11-26-1105", "validation", 62, 37, 16, 9),
    ("2021-11-30-1403", "confirmation", 63, 37, 17, 9),
    ("2021-11-30-1504", "confirmation", 59, 35, 16, 8),
]


@pytest.mark.parametrize(("sid", "role", "n", "rep", "new", "oor"), SESSIONS)
def test_sessions_rows_and_posture_groups_match_upstream(
    sid: str, role: str, n: int, rep: int, new: int, oor: int
) -> None:
    s = load_tiago_mocap(sid)
    assert (s.session_id, s.role, len(s)) == (sid, role, n)
    assert s.theta.shape == (n, 8) and s.theta.dtype == F64
    assert s.points.shape == (n, 4, 3) and torch.equal(s.bl, s.points[:, 0])
    assert (int(s.repeated.sum()), int(s.new.sum()), int(s.out_of_range.sum())) == (rep, new, oor)
    assert not bool((s.repeated & s.new).any() or (s.new & s.out_of_range).any())
    assert bool((s.repeated | s.new | s.out_of_range).all())
    # one rigid body: BL-BR 158.24 mm, BL-TR 165.65 mm, BL-TL 105.91 mm (SOURCE.md)
    for j, mm in ((1, 158.24), (2, 165.65), (3, 105.91)):
        dist = (s.points[:, 0] - s.points[:, j]).norm(dim=1) * 1000
        assert (dist - mm).abs().max() < 0.01
    # torso in metres (0.015-0.350), arm joints in radians
    assert 0.0 < float(s.theta[:, 0].min()) and float(s.theta[:, 0].max()) < 0.36


def test_groups_follow_the_protocol_definition_written_out() -> None:
    """repeated: every joint within 0.01 of some training posture; new: in training range ±0.05."""
    train = load_tiago_mocap("training").theta
    val = load_tiago_mocap("validation")
    lo, hi = train.min(0).values - 0.05, train.max(0).values + 0.05
    for i in range(len(val)):
        q = val.theta[i]
        rep = any(bool(((q - t).abs() < 0.01).all()) for t in train)
        inside = bool(((q >= lo) & (q <= hi)).all())
        assert bool(val.repeated[i]) == rep
        assert bool(val.new[i]) == (not rep and inside)
        assert bool(val.out_of_range[i]) == (not rep and not inside)


def test_lookup_by_role_id_or_file_and_errors() -> None:
    assert tiago_mocap_sessions("confirmation") == ("2021-11-30-1403", "2021-11-30-1504")
    a = load_tiago_mocap("validation")
    b = load_tiago_mocap("qualisys_2021-11-26_static_postures.csv")
    assert torch.equal(a.theta, b.theta)
    with pytest.raises(ValueError, match="ambiguous"):
        load_tiago_mocap("confirmation")
    with pytest.raises(ValueError, match="unknown session"):
        load_tiago_mocap("test")
    with pytest.raises(ValueError, match="expected a role"):
        load_tiago_mocap(3)  # type: ignore[arg-type]


def test_a_changed_file_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    real = tm._read_bytes

    def tampered(name: str) -> bytes:
        data = real(name)
        return (
            data.replace(b"0.75", b"0.76", 1)
            if name.endswith("11-26_static_postures.csv")
            else data
        )

    monkeypatch.setattr(tm, "_read_bytes", tampered)
    with pytest.raises(ValueError, match="sha256 .* differs from protocol.yaml"):
        load_tiago_mocap("validation")
    load_tiago_mocap("training")  # untouched files still load


def test_shipped_files_are_verbatim_with_attribution() -> None:
    here = Path(tm.__file__).parent
    names = {p.name for p in here.iterdir()}
    assert {"SOURCE.md", "LICENSE-figaroh-plus.txt", "protocol.yaml"} <= names
    assert "Thanh Nguyen" in (here / "SOURCE.md").read_text(encoding="utf-8")
    assert "Apache License" in (here / "LICENSE-figaroh-plus.txt").read_text(encoding="utf-8")


def test_joint_order_is_the_urdf_chain_order() -> None:
    robot = _tiago_robot()
    assert robot.joint_names == tm.JOINT_NAMES
    assert robot.joint_codes == "PRRRRRRR"


# ----------------------------------------------------------------------------- protocol
QUICK = ("registration", "joint offsets")


def test_protocol_and_script_quick(tmp_path: Path) -> None:
    """bench_tiago.py --quick: fit on training, choose on validation, report confirmation."""
    _tiago_robot()
    out = tmp_path / "tiago.json"
    argv = sys.argv
    sys.argv = [str(ROOT / "scripts" / "bench_tiago.py"), "--quick", "--json", str(out)]
    try:
        with pytest.raises(SystemExit) as exit_info:
            runpy.run_path(str(ROOT / "scripts" / "bench_tiago.py"), run_name="__main__")
    finally:
        sys.argv = argv
    assert exit_info.value.code == 0
    res = json.loads(out.read_text())
    assert {
        "validation_rmse_mm",
        "confirmation_rmse_mm",
        "new_postures_confirmation_rmse_mm",
        "chosen",
    } <= set(res)
    assert res["chosen"]["selected_on"] == "validation"
    assert all(math.isfinite(v) for v in res["confirmation_rmse_mm"])
    reg = res["models"]["registration"]
    # the same 9-parameter model on the same 37 postures: upstream reports 3.37 mm train RMSE
    assert abs(reg["train"] - 3.37) < 0.1 and reg["n_parameters"] == 9
    off = res["models"]["joint offsets"]
    # upstream's joint-offset model: 2.88 mm train RMSE
    assert abs(off["train"] - 2.88) < 0.1
    ch = res["models"]["chosen (ours)"]
    assert ch["validation"] == pytest.approx(min(c["position_rmse_mm"] for c in res["candidates"]))
    assert ch["validation"] < reg["validation"]


def test_validation_only_mode_does_not_load_confirmation(monkeypatch: pytest.MonkeyPatch) -> None:
    from paper import tiago as tx

    _tiago_robot()
    loaded: list[str] = []
    real = tx.load_tiago_mocap

    def spy(session: str):
        loaded.append(session)
        return real(session)

    monkeypatch.setattr(tx, "load_tiago_mocap", spy)
    res = tx.run_tiago_protocol(methods=QUICK, measure="points", evaluate_on="validation")
    assert loaded == ["training", "validation"]
    assert all(math.isnan(v) for v in res.rows["chosen (ours)"]["confirmation"])
    with pytest.raises(ValueError, match="evaluate_on"):
        tx.run_tiago_protocol(evaluate_on="confirmation2")
    with pytest.raises(ValueError, match="measure"):
        tx.run_tiago_protocol(measure="markers")


# ----------------------------------------------------------------------------- geometric
def test_from_geometry_matches_pk_fk_and_perturbations_are_rigid() -> None:
    from kbmap_torch import so3
    from kbmap_torch.calibration import make_rigid
    from kbmap_torch.tensor_train import TensorTrainKBMap, chain_geometry

    robot = _tiago_robot()
    gen = torch.Generator().manual_seed(3)
    geom = chain_geometry(robot)
    twists = 0.01 * torch.randn(geom.n_joints, 6, generator=gen, dtype=F64)
    theta = robot.lower + (robot.upper - robot.lower) * torch.rand(40, 8, generator=gen, dtype=F64)
    tool = torch.tensor([0.03, -0.02, 0.15], dtype=F64)
    model = TensorTrainKBMap.from_geometry(geom, points=tool, dtype=F64)
    pose = robot.fk(theta)
    ref = pose[:, :3, :3] @ tool + pose[:, :3, 3]
    with torch.no_grad():
        assert (model(theta) - ref).abs().max() < 1e-12
    # perturbed origins: an independent chain product of 4x4 matrices
    origins = geom.origins @ make_rigid(so3.exp(twists[:, :3]), twists[:, 3:])
    pert = TensorTrainKBMap.from_geometry(geom, points=tool, origins=origins, dtype=F64)
    t = torch.eye(4, dtype=F64).expand(40, 4, 4)
    for k in range(8):
        j = torch.eye(4, dtype=F64).repeat(40, 1, 1)
        if k == 0:
            j[:, :3, 3] = geom.axes[0] * theta[:, 0:1]
        else:
            kk = torch.linalg.matrix_exp(
                torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=F64)  # arm axes are z
                * theta[:, k, None, None]
            )
            assert bool((geom.axes[k] == torch.tensor([0.0, 0, 1], dtype=F64)).all())
            j[:, :3, :3] = kk
        t = t @ origins[k] @ j
    ref2 = (t @ geom.end)[:, :3, :3] @ tool + (t @ geom.end)[:, :3, 3]
    with torch.no_grad():
        assert (pert(theta) - ref2).abs().max() < 1e-12


def test_fit_chain_recovers_a_perturbed_chain_with_compliance() -> None:
    """Noise-free 4-marker data of a perturbed TIAGo chain + compliance: reproduced exactly."""
    from kbmap_torch import so3
    from kbmap_torch.calibration import GravityLever, chain_model, fit_chain, make_rigid
    from kbmap_torch.tensor_train import TensorTrainKBMap, chain_geometry

    robot = _tiago_robot()
    gen = torch.Generator().manual_seed(5)
    geom = chain_geometry(robot)
    twists = 0.01 * torch.randn(geom.n_joints, 6, generator=gen, dtype=F64)
    theta = load_tiago_mocap("training").theta
    pts = torch.tensor(
        [[0.05, 0.0, 0.2], [0.05, 0.15, 0.2], [-0.05, 0.15, 0.2], [-0.05, 0.0, 0.2]], dtype=F64
    )
    lever = GravityLever(geom, pts[0])
    comp = torch.tensor([0.0, 0.0, 0.01, 0.04, 0.0, 0.01, 0.05, 0.0], dtype=F64)
    origins = geom.origins @ make_rigid(so3.exp(twists[:, :3]), twists[:, 3:])
    base = make_rigid(
        so3.exp(torch.tensor([0.0, 0.0, 1.5708], dtype=F64)),
        torch.tensor([0.3, -0.1, 0.05], dtype=F64),
    )
    truth = TensorTrainKBMap.from_geometry(
        geom, left=base[:3], points=pts, origins=origins, dtype=F64
    )
    with torch.no_grad():
        y = truth(theta + lever(theta) * comp).reshape(-1, 4, 3)
    base0 = make_rigid(so3.exp(torch.tensor([0.02, 0, 0], dtype=F64)) @ base[:3, :3], base[:3, 3])
    fit = fit_chain(
        geom, theta, y, "points", base0=base0, tool0=pts + 0.01, lever=lever, iterations=100
    )
    with torch.no_grad():
        err = (chain_model(geom, fit)(theta).reshape(-1, 4, 3) - y).norm(dim=-1).max()
    assert float(err) < 1e-8
    # the gravity lever of a vertical joint axis (arm_1) is zero, of the prismatic torso 0
    f = lever(theta)
    assert float(f[:, :2].abs().max()) < 1e-12 and float(f[:, 3].abs().max()) > 0.1
    with pytest.raises(ValueError, match="ridge"):
        fit_chain(geom, theta, y, "points", base0=base, tool0=pts, ridge=-1.0)
