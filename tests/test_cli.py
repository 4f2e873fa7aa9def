"""The ``kbmap`` command line, end to end.

Numbers are checked against the closed-form DH kinematics of ``tests/reference.py`` (not
against kbmap_torch's own robots). Bad input is checked twice: in-process through ``main()``
(fast, every case) and as a real process (``python -m kbmap_torch.cli``): one line
``kbmap: error: ...`` on stderr, exit status 1, no traceback.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import torch
from reference import PAPER_2R, dh_fk

from kbmap_torch import KBMapLayer
from kbmap_torch.cli import main
from kbmap_torch.data_files import write_data
from kbmap_torch.io import FORMAT, load_model_file, save_model
from kbmap_torch.robots import available

F64 = torch.float64
SHIPPED = Path(__file__).resolve().parents[1] / "kbmap_torch" / "robots" / "data"


def p2r(q: torch.Tensor) -> torch.Tensor:
    """Closed-form position of the paper's 2R arm (a = 100, 50 mm; twist 90°)."""
    return dh_fk(q, PAPER_2R["a"], PAPER_2R["d"], PAPER_2R["alpha"])[..., :3, 3]


def whole(n: int, d: int, seed: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(n, d, generator=g, dtype=F64) - 1) * math.pi


def run(argv: Sequence[object], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_error(rc: int, err: str, pattern: str) -> None:
    import re

    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1, err
    assert len(lines) == 1, err
    assert lines[0].startswith("kbmap: error: "), err
    assert re.search(pattern, lines[0]), lines[0]
    assert "Traceback" not in err


# ============================================================================== commands
def test_help_everywhere(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ([], ["robots"], ["fit"], ["eval"], ["ik"], ["demo"]):
        with pytest.raises(SystemExit) as exc:
            main([*cmd, "--help"])
        assert exc.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: kbmap")
    assert main([]) == 2  # no command: help, usage status
    assert "COMMAND" in capsys.readouterr().out


def test_robots_lists_every_shipped_arm(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run(["robots"], capsys)
    assert rc == 0
    for name in available():
        assert name in out
    rc, out, _ = run(["robots", "--json"], capsys)
    rows = {r["name"]: r for r in json.loads(out)}
    assert set(rows) == set(available())
    assert rows["paper_2r"]["dof"] == 2 and rows["paper_2r"]["joints"] == "RR"
    assert rows["stanford"]["joints"] == "RRPRRR"
    assert rows["panda"]["dof"] == 7


def test_fit_eval_ik_session(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "p2r.pt"
    rc, out, err = run(
        ["fit", "--robot", "paper_2r", "--region", "in:45", "--pose", "-o", model], capsys
    )
    assert rc == 0, err
    assert "saved" in out and err == ""
    mf = load_model_file(model)
    assert mf.outputs == "pose" and mf.model.joint_codes == "RR"
    assert mf.metadata["robot"] == "paper_2r" and mf.metadata["region"] == "in:45"
    assert mf.metadata["samples"] == math.ceil(1.5 * 9)
    assert mf.metadata["joint_lower"] == [-math.pi, -math.pi]
    q = whole(500, 2)
    with torch.no_grad():
        err_m = (mf.model(q)[:, :3] - p2r(q)).norm(dim=-1).max()
    assert err_m < 1e-9  # learned in +-45 deg, exact over the whole circle

    rc, out, err = run(["eval", "--model", model, "--samples", "300", "--json"], capsys)
    assert rc == 0, err
    res = json.loads(out)
    assert list(res) == ["interpolation: Θ_in(45°)", "extrapolation: Θ_out(45°)"]
    for stats in res.values():
        assert stats["n"] == 300
        assert stats["max_mm"] < 1e-6 and stats["rot_max_deg"] < 1e-6
    rc, out, _ = run(
        ["eval", "--model", model, "--robot", "paper_2r", "--region", "limits"], capsys
    )
    assert rc == 0 and "whole joint space" in out and "joint limits" in out

    q_star = torch.tensor([[0.3, -1.2], [2.5, 0.7]], dtype=F64)
    targets = p2r(q_star)
    rc, out, err = run(
        [
            "ik",
            "--model",
            model,
            "--target",
            *targets.flatten().tolist(),
            "5",
            "5",
            "5",
            "--json",
        ],  # fmt: skip
        capsys,
    )
    assert rc == 0, err
    res = json.loads(out)
    assert res["converged"] == [True, True, False]  # the third target is out of reach
    sol = torch.tensor(res["q"], dtype=F64)
    reached = p2r(sol[:2])
    assert (reached - targets).norm(dim=-1).max() < 1e-3
    assert torch.allclose(torch.tensor(res["true_error_mm"][:2], dtype=F64),
                          (reached - targets).norm(dim=-1) * 1000, atol=1e-9)  # fmt: skip
    rc, out, _ = run(
        ["ik", "--model", model, "--target", *targets[0].tolist(), "--output", tmp_path / "q.csv"],
        capsys,
    )
    assert rc == 0 and "1/1 converged" in out and (tmp_path / "q.csv").exists()


def test_fit_and_eval_from_data_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    g = torch.Generator().manual_seed(3)
    q_train = (2 * torch.rand(30, 2, generator=g, dtype=F64) - 1) * 1.0
    write_data(tmp_path / "train.csv", q_train, p2r(q_train), joint_columns="joint1,joint2")
    q_test = whole(40, 2)
    write_data(tmp_path / "test.npz", q_test, p2r(q_test), joint_columns="a,b",
               target_columns="x1,y1,z1")  # fmt: skip
    # without a robot: --joint-types is required, columns joint1,joint2 are found by suffix
    rc, _, err = run(["fit", "--data", tmp_path / "train.csv", "-o", tmp_path / "m.pt"], capsys)
    assert_one_error(rc, err, "needs --joint-types")
    rc, out, err = run(
        ["fit", "--data", tmp_path / "train.csv", "--joint-types", "RR", "-o", tmp_path / "m.pt"],
        capsys,
    )
    assert rc == 0, err
    assert "30 samples" in out
    mf = load_model_file(tmp_path / "m.pt")
    assert mf.metadata["joint_columns"] == ["joint1", "joint2"]
    with torch.no_grad():
        assert (mf.model(q_test) - p2r(q_test)).norm(dim=-1).max() < 1e-9
    rc, out, err = run(
        [
            "eval",
            "--model",
            tmp_path / "m.pt",
            "--data",
            tmp_path / "test.npz",
            "--joint-columns",
            "a,b",
            "--json",
        ],  # fmt: skip
        capsys,
    )
    assert rc == 0, err
    res = json.loads(out)
    assert res["data: test.npz"]["n"] == 40
    inside = ((q_test >= q_train.min(0).values) & (q_test <= q_train.max(0).values)).all(1)
    assert res["  outside training range"]["n"] == int((~inside).sum())
    assert all(s["max_mm"] < 1e-6 for s in res.values())
    # with a robot, its joint names are the default columns
    rc, _, err = run(
        ["fit", "--data", tmp_path / "train.csv", "--robot", "paper_2r", "-o", tmp_path / "r.pt"],
        capsys,
    )
    assert rc == 0, err
    assert load_model_file(tmp_path / "r.pt").metadata["robot"] == "paper_2r"


def test_shipped_robot_with_another_end_link(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, out, err = run(
        ["fit", "--robot", "puma560", "--end-link", "link3", "-o", tmp_path / "m.pt"], capsys
    )
    assert rc == 0, err
    assert "3 joints RRR, base_link -> link3" in out
    mf = load_model_file(tmp_path / "m.pt")
    assert mf.model.joint_codes == "RRR"
    assert mf.metadata["robot_source"]["end_link"] == "link3"
    rc, out, err = run(["eval", "--model", tmp_path / "m.pt", "--samples", "50", "--json"], capsys)
    assert rc == 0, err  # the stored source (shipped arm + end link) finds the chain again
    assert all(s["max_mm"] < 1e-6 for s in json.loads(out).values())


def test_too_few_samples_warns_and_says_how_bad(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, out, err = run(
        [
            "fit",
            "--robot",
            "paper_6r",
            "--samples",
            "40",
            "--check-samples",
            "200",
            "-o",
            tmp_path / "m.pt",
            "--json",
        ],  # fmt: skip
        capsys,
    )
    assert rc == 0
    assert err.startswith("kbmap: warning: underdetermined fit: rank 40 < 729")
    assert "minimum-norm" in err
    res = json.loads(out)
    assert res["fit"]["underdetermined"] is True
    assert res["held_out"]["mean_mm"] > 10.0  # reported, not hidden
    assert load_model_file(tmp_path / "m.pt").metadata["fit"]["rank"] == 40


def _bad_files(tmp_path: Path) -> dict[str, Path]:
    files = {
        "malformed_urdf": tmp_path / "bad.urdf",
        "nan_csv": tmp_path / "nan.csv",
        "cols_csv": tmp_path / "cols.csv",
        "model_2r": tmp_path / "m2r.pt",
        "evil": tmp_path / "evil.pt",
    }
    files["malformed_urdf"].write_text('<robot name="x"><link name="a"/>')
    files["nan_csv"].write_text("q1,q2,x,y,z\n0.1,0.2,1,2,3\n0.1,nan,1,2,3\n")
    files["cols_csv"].write_text("q1,q2,x,y,z\n0.1,0.2,1,2,3\n0.1,0.2,1,2\n")
    layer = KBMapLayer("RR", 3, dtype=F64)
    q = whole(20, 2)
    layer.fit_exact(q, p2r(q))
    save_model(layer, files["model_2r"], metadata={"robot": "paper_2r",
               "robot_source": {"kind": "shipped", "name": "paper_2r"}})  # fmt: skip

    class Marker:
        def __reduce__(self) -> tuple[Any, tuple[str, str]]:
            return (open, (str(tmp_path / "PWNED"), "w"))

    torch.save(
        {"format": FORMAT, "format_version": 1, "kind": "KBMapLayer",
         "config": layer.get_config(), "dtype": "float64",
         "parameters": {"control_net": layer.control_net.detach()}, "x": Marker()},
        files["evil"],
    )  # fmt: skip
    return files


def bad_cases(tmp_path: Path, f: dict[str, Path]) -> dict[str, tuple[list[str], str]]:
    """name -> (argv, pattern of the one error line)."""
    out = str(tmp_path / "x.pt")
    ur5 = str(SHIPPED / "ur5.urdf")
    return {
        "missing_urdf": (
            ["fit", "--urdf", str(tmp_path / "nope.urdf"), "--end-link", "e", "-o", out],
            "URDF file not found",
        ),
        "malformed_urdf": (
            ["fit", "--urdf", str(f["malformed_urdf"]), "--end-link", "a", "-o", out],
            "malformed URDF XML",
        ),
        "unknown_link": (
            ["fit", "--urdf", ur5, "--end-link", "gripper", "-o", out],
            "unknown end link 'gripper'; the URDF has links: 'base_link'",
        ),
        "unknown_root": (
            ["fit", "--urdf", ur5, "--end-link", "tool0", "--root-link", "x", "-o", out],
            "unknown root link 'x'",
        ),
        "urdf_without_end": (["fit", "--urdf", ur5, "-o", out], "--urdf needs --end-link"),
        "unknown_robot": (["fit", "--robot", "r2d2", "-o", out], "unknown robot 'r2d2'"),
        "nan_data": (
            ["fit", "--data", str(f["nan_csv"]), "--joint-types", "RR", "-o", out],
            r"line 3 \(data row 1\), column 'q2': 'nan' is not a finite number",
        ),
        "column_count": (
            ["fit", "--data", str(f["cols_csv"]), "--joint-types", "RR", "-o", out],
            "line 3 has 4 fields, the header has 5",
        ),
        "wrong_joint_count": (
            ["fit", "--data", str(f["nan_csv"]), "--joint-types", "RRR", "-o", out],
            "3 joint values",
        ),
        "missing_column": (
            [
                "fit",
                "--data",
                str(f["nan_csv"]),
                "--joint-types",
                "RR",
                "--target-columns",
                "x,y,w",
                "-o",
                out,
            ],  # fmt: skip
            r"target column\(s\) \['w'\] not found",
        ),
        "other_layout": (
            ["eval", "--model", str(f["model_2r"]), "--robot", "panda"],
            r"model is for joint layout 'RR' \(2 joints\), but robot 'panda' has 'RRRRRRR'",
        ),
        "other_layout_ik": (
            [
                "ik",
                "--model",
                str(f["model_2r"]),
                "--target",
                "0",
                "0",
                "0",
                "--limits-from-robot",
                "puma560",
            ],  # fmt: skip
            "joint layout 'RR'",
        ),
        "malicious_model": (
            ["eval", "--model", str(f["evil"]), "--robot", "paper_2r"],
            "refused to load.*nothing from the file was run",
        ),
        "missing_model": (
            ["eval", "--model", str(tmp_path / "none.pt")],
            "model file not found",
        ),
        "not_a_model": (
            ["ik", "--model", str(f["nan_csv"]), "--target", "0", "0", "0"],
            "not a kbmap_torch model file",
        ),
        "ik_triples": (
            ["ik", "--model", str(f["model_2r"]), "--target", "0", "0"],
            "X Y Z triples",
        ),
        "no_robot_for_eval": (
            ["eval", "--model", str(f["model_2r"]).replace("m2r", "x")],
            "model file not found",
        ),
        "output_dir_missing": (
            ["fit", "--robot", "paper_2r", "-o", str(tmp_path / "no" / "m.pt")],
            "does not exist",
        ),
        "prismatic_region": (
            ["fit", "--robot", "stanford", "--region", "in:45", "-o", out],
            "revolute joints only",
        ),
    }


def test_bad_input_in_process(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = _bad_files(tmp_path)
    for name, (argv, pattern) in bad_cases(tmp_path, f).items():
        rc, _, err = run(argv, capsys)
        try:
            assert_one_error(rc, err, pattern)
        except AssertionError as exc:
            raise AssertionError(f"case {name}: {exc}") from None
    assert not (tmp_path / "PWNED").exists()
    assert not (tmp_path / "x.pt").exists()  # nothing half-written
    # eval of a model that names no robot needs one
    layer = KBMapLayer("RR", 3, dtype=F64)
    save_model(layer, tmp_path / "anon.pt")
    rc, _, err = run(["eval", "--model", tmp_path / "anon.pt"], capsys)
    assert_one_error(rc, err, "eval needs --robot")


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, pattern in [
        (["fit", "--robot", "paper_2r", "--region", "in:0", "-o", "m.pt"], "argument --region"),
        (["fit", "--robot", "paper_2r"], "required: -o/--output"),
        (["fit", "--robot", "paper_2r", "--samples", "0", "-o", "m.pt"], "positive integer"),
        (["fit", "--robot", "a", "--urdf", "b", "-o", "m.pt"], "not allowed with"),
        (["fit", "--robot", "a", "--ridge", "-1", "-o", "m.pt"], "argument --ridge"),
        (["eval", "--model", "m.pt", "--samples", "-3"], "positive integer"),
    ]:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("usage: kbmap") and pattern in err, err


# ============================================================================== real processes
def _spawn(argv: Sequence[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "kbmap_torch.cli", *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,  # a hang guard only (a loaded machine stretches wall time)
    )


def test_bad_input_as_a_process(tmp_path: Path) -> None:
    """Each bad-input case of the brief as a real ``python -m kbmap_torch.cli`` process."""
    f = _bad_files(tmp_path)
    cases = bad_cases(tmp_path, f)
    chosen = ["missing_urdf", "malformed_urdf", "unknown_link", "nan_data", "column_count",
              "other_layout", "malicious_model"]  # fmt: skip
    few = ["fit", "--robot", "paper_6r", "--samples", "30", "--check-samples", "0",
           "-o", str(tmp_path / "few.pt")]  # fmt: skip
    jobs = {name: cases[name][0] for name in chosen} | {"few_samples": few}
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {name: pool.submit(_spawn, argv, tmp_path) for name, argv in jobs.items()}
        results = {name: fut.result() for name, fut in futures.items()}
    for name in chosen:
        r = results[name]
        try:
            assert_one_error(r.returncode, r.stderr, cases[name][1])
        except AssertionError as exc:
            raise AssertionError(f"case {name}: {exc}") from None
        assert "kbmap: error" not in r.stdout
    assert not (tmp_path / "PWNED").exists()
    r = results["few_samples"]
    assert r.returncode == 0, r.stderr
    assert len(r.stderr.splitlines()) == 1, r.stderr
    assert r.stderr.startswith("kbmap: warning: underdetermined fit: rank 30 < 729")
    assert "saved" in r.stdout and (tmp_path / "few.pt").exists()


# ============================================================================== demo
def test_demo_library_function(tmp_path: Path) -> None:
    from kbmap_torch.demo import run_demo

    lines: list[str] = []
    rep = run_demo(
        "paper_2r", out_dir=tmp_path / "out", quick=True, n_eval=100, n_targets=6,
        log=lines.append,
    )  # fmt: skip
    assert rep.n_train == math.ceil(1.5 * 9) and rep.rank == 9
    assert rep.interpolation.max_mm < 1e-6 and rep.extrapolation.max_mm < 1e-6
    assert rep.interpolation.n == rep.extrapolation.n == 100
    assert rep.ik.n_targets == 6
    assert rep.ik.verified_on_robot == rep.ik.converged_on_model >= 5
    assert rep.ik.true_errors.max_mm <= 1.0 + 1e-9
    assert any("verified on the true chain" in ln for ln in lines)
    saved = load_model_file(tmp_path / "out" / "model.pt")
    q = whole(200, 2)
    with torch.no_grad():
        assert (saved.model(q)[:, :3] - p2r(q)).norm(dim=-1).max() < 1e-9
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["ik"]["n_targets"] == 6
    pytest.importorskip("matplotlib")
    assert rep.figure_path is not None and Path(rep.figure_path).stat().st_size > 10_000


def test_demo_without_matplotlib(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from kbmap_torch.demo import run_demo

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    lines: list[str] = []
    rep = run_demo("paper_2r", out_dir=tmp_path, quick=True, n_eval=20, n_targets=2,
                   log=lines.append)  # fmt: skip
    assert rep.figure_path is None
    assert any("matplotlib is not installed" in ln for ln in lines)
    assert not (tmp_path / "demo.png").exists()
    assert (tmp_path / "model.pt").exists()


@pytest.mark.slow
def test_make_demo_finishes_in_two_minutes(tmp_path: Path) -> None:
    import resource

    # CPU seconds of the child (user + sys), not wall time: a loaded CI machine stretches the
    # wall clock, not the work. Two minutes on each of this machine's two cores at most.
    def cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    c0 = cpu()
    r = _spawn(["demo", "--out", str(tmp_path / "demo_out")], tmp_path)
    secs = cpu() - c0
    assert r.returncode == 0, r.stderr
    assert "verified on the true chain" in r.stdout
    assert secs < 240, f"demo took {secs:.0f} CPU s"


def test_model_for_another_robot_with_the_same_layout_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / "puma.pt"
    rc, _, err = run(["fit", "--robot", "puma560", "--samples", "800", "-o", model], capsys)
    assert rc == 0, err
    for argv in (
        ["eval", "--model", model, "--robot", "ur5", "--samples", "50"],  # both 6R
        ["ik", "--model", model, "--target", "0.3", "0.1", "0.4", "--limits-from-robot", "ur5"],
    ):
        rc, _, err = run(argv, capsys)
        assert_one_error(rc, err, r"fitted for robot 'puma560', not 'ur5'")


def test_corrupt_npz_is_one_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "cut.npz"
    bad.write_bytes(b"PK\x03\x04" + b"\x00" * 20)  # a zip signature, then nothing
    rc, _, err = run(["fit", "--robot", "paper_2r", "--data", bad, "-o", tmp_path / "m.pt"], capsys)
    assert_one_error(rc, err, "not a readable NPZ file")
