"""Model files (kbmap_torch.io) and data files (kbmap_torch.data_files).

Round trips are bit-exact; every malformed or unsafe file is a ValueError naming the problem;
the malicious-pickle tests first prove that the payload *would* run code when unpickled
normally, then that loading a model file never runs it.
"""

from __future__ import annotations

import csv
import math
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import kbmap_torch
from kbmap_torch import KBMapLayer
from kbmap_torch.data_files import (
    POSE_COLUMNS,
    default_joint_columns,
    default_target_columns,
    parse_columns,
    read_data,
    write_data,
)
from kbmap_torch.io import (
    FORMAT,
    FORMAT_VERSION,
    joint_limits_from_metadata,
    load_model,
    load_model_file,
    save_model,
)

F64 = torch.float64
TIAGO = Path("/work/shared/data/tiago-mocap/qualisys_2021-11-30_static_postures.csv")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_layer(joint_types: str, out: int, dtype: torch.dtype = F64, **kw: Any) -> KBMapLayer:
    layer = KBMapLayer(joint_types, out, dtype=dtype, **kw)
    with torch.no_grad():
        layer.control_net.copy_(torch.randn(layer.control_net.shape, generator=gen(), dtype=F64))
    return layer


def theta_for(layer: KBMapLayer, n: int = 64) -> torch.Tensor:
    t = (2 * torch.rand(n, layer.n_joints, generator=gen(1), dtype=F64) - 1) * math.pi
    for k, (lo, hi) in zip(layer._pri, layer.prismatic_limits, strict=True):
        t[:, k] = lo + (hi - lo) * torch.rand(n, generator=gen(2), dtype=F64)
    return t


def payload_of(path: Path) -> dict[str, Any]:
    out: dict[str, Any] = torch.load(path, weights_only=True)
    return out


# ============================================================================ round trips
LAYOUTS = [
    ("RRR", 3, {}),
    ("RPR", 12, {"basis": "bezier", "alpha": 1.1, "prismatic_limits": [(0.1, 0.7)]}),
    ("PRP", 5, {"prismatic": "quadratic", "prismatic_limits": [(-1.0, 2.0), (0.0, 0.3)]}),
]


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize(("joint_types", "out", "kw"), LAYOUTS)
def test_round_trip_is_bit_exact(
    tmp_path: Path, joint_types: str, out: int, kw: dict[str, Any], dtype: torch.dtype
) -> None:
    layer = random_layer(joint_types, out, dtype, **kw)
    path = tmp_path / "m.pt"
    save_model(layer, path, metadata={"robot": "r", "joint_names": ["a", "b", "c"]})
    loaded = load_model(path)
    assert isinstance(loaded, KBMapLayer)
    assert loaded.get_config() == layer.get_config()
    assert loaded.dtype == dtype
    assert torch.equal(loaded.control_net, layer.control_net)
    assert torch.equal(loaded.basis_matrix, layer.basis_matrix)
    th = theta_for(layer)
    with torch.no_grad():
        assert torch.equal(loaded(th), layer(th))
        assert torch.equal(loaded.jacobian(th), layer.jacobian(th))
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())  # atomic write


def test_layer_save_and_load_delegate(tmp_path: Path) -> None:
    layer = random_layer("RR", 12)
    path = tmp_path / "m.pt"
    layer.save(path)
    loaded = KBMapLayer.load(path)
    assert torch.equal(loaded.control_net, layer.control_net)
    mf = load_model_file(path)
    assert mf.outputs == "pose"
    assert mf.metadata == {}


def test_metadata_and_header_round_trip(tmp_path: Path) -> None:
    layer = random_layer("RRR", 3)
    meta = {
        "robot": "paper_6r",
        "joint_names": ("j1", "j2", "j3"),  # tuples come back as lists
        "joint_lower": [-1.0, -2.0, -3.0],
        "joint_upper": [1.0, 2.0, 3.0],
        "fit": {"rank": 27, "condition_number": math.inf, "underdetermined": False},
        "note": None,
    }
    save_model(layer, tmp_path / "m.pt", metadata=meta)
    mf = load_model_file(tmp_path / "m.pt")
    assert mf.metadata == {**meta, "joint_names": ["j1", "j2", "j3"]}
    assert mf.library_version == kbmap_torch.__version__
    assert mf.format_version == FORMAT_VERSION
    assert mf.outputs == "position"
    raw = payload_of(tmp_path / "m.pt")
    assert raw["format"] == FORMAT
    assert raw["config"] == layer.get_config()
    assert set(raw["parameters"]) == {"control_net"}
    assert joint_limits_from_metadata(mf.metadata, 3) == ([-1.0, -2.0, -3.0], [1.0, 2.0, 3.0])
    assert joint_limits_from_metadata({}, 3) is None


def test_load_in_another_dtype(tmp_path: Path) -> None:
    layer = random_layer("RR", 3, torch.float32)
    save_model(layer, tmp_path / "m.pt")
    loaded = load_model(tmp_path / "m.pt", dtype=F64)
    assert loaded.dtype == F64
    assert torch.equal(loaded.control_net, layer.control_net.to(F64))
    # the constants are re-derived in float64, not upcast from float32
    assert torch.equal(loaded.basis_matrix, KBMapLayer("RR", 3, dtype=F64).basis_matrix)


def test_saving_does_not_change_the_module(tmp_path: Path) -> None:
    layer = random_layer("RR", 3).requires_grad_(True)
    before = layer.control_net.detach().clone()
    save_model(layer, tmp_path / "m.pt")
    assert layer.control_net.requires_grad
    assert torch.equal(layer.control_net.detach(), before)


def test_tensor_train_round_trip(tmp_path: Path) -> None:
    tt = pytest.importorskip("kbmap_torch.tensor_train")
    model = tt.TensorTrainKBMap("RPR", 3, prismatic_limits=[(0.0, 0.5)], dtype=F64)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen(), dtype=F64))
    save_model(model, tmp_path / "tt.pt")
    mf = load_model_file(tmp_path / "tt.pt")
    assert type(mf.model) is tt.TensorTrainKBMap
    for (n1, p1), (n2, p2) in zip(
        model.named_parameters(), mf.model.named_parameters(), strict=True
    ):
        assert n1 == n2
        assert torch.equal(p1, p2)
    th = theta_for(KBMapLayer("RPR", 3, prismatic_limits=[(0.0, 0.5)]))
    with torch.no_grad():
        assert torch.equal(mf.model(th), model(th))
    with pytest.raises(ValueError, match="not a KBMapLayer"):
        load_model(tmp_path / "tt.pt")
    with pytest.raises(ValueError, match="holds a TensorTrainKBMap, not a KBMapLayer"):
        KBMapLayer.load(tmp_path / "tt.pt")


# ============================================================================ malicious files
class _Marker:
    """Unpickling this calls ``open(path, "w")``: it creates ``path`` (a harmless marker)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (open, (self.path, "w"))


def test_malicious_pickle_payload_really_runs_code_when_unpickled(tmp_path: Path) -> None:
    # The control experiment: without weights_only this payload creates the marker.
    marker = tmp_path / "PWNED"
    data = pickle.dumps({"format": FORMAT, "x": _Marker(marker)}, protocol=2)
    obj = pickle.loads(data)
    obj["x"].close()
    assert marker.exists()


@pytest.mark.parametrize("writer", ["torch.save", "pickle-protocol-2"])
def test_malicious_model_file_is_refused_without_running_code(tmp_path: Path, writer: str) -> None:
    marker = tmp_path / "PWNED"
    layer = random_layer("RR", 3)
    payload = {
        "format": FORMAT,
        "format_version": 1,
        "kind": "KBMapLayer",
        "config": layer.get_config(),
        "dtype": "float64",
        "parameters": {"control_net": layer.control_net.detach()},
        "metadata": {"evil": _Marker(marker)},
    }
    path = tmp_path / "evil.pt"
    if writer == "torch.save":
        torch.save(payload, path)
    else:
        payload["parameters"] = {}
        path.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(ValueError, match=r"refused to load.*GLOBAL.*open"):
        load_model(path)
    assert not marker.exists()


def test_not_a_model_file(tmp_path: Path) -> None:
    (tmp_path / "a.pt").write_text("<robot/>")
    with pytest.raises(ValueError, match="not a kbmap_torch model file"):
        load_model(tmp_path / "a.pt")
    torch.save(torch.zeros(3), tmp_path / "b.pt")
    with pytest.raises(ValueError, match="holds a Tensor"):
        load_model(tmp_path / "b.pt")
    torch.save({"format": "something else"}, tmp_path / "c.pt")
    with pytest.raises(ValueError, match="format 'something else'"):
        load_model(tmp_path / "c.pt")
    with pytest.raises(FileNotFoundError, match="model file not found"):
        load_model(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="not a file"):
        load_model(tmp_path)


def _tampered(tmp_path: Path, change: Any) -> Path:
    layer = random_layer("RRR", 3)
    path = tmp_path / "m.pt"
    save_model(layer, path)
    payload = payload_of(path)
    change(payload)
    torch.save(payload, path)
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p.pop("parameters"), r"missing the key\(s\) \['parameters'\]"),
        (lambda p: p.pop("config"), r"missing the key\(s\) \['config'\]"),
        (lambda p: p.update(format_version=FORMAT_VERSION + 1), "newer kbmap_torch"),
        (lambda p: p.update(format_version="1"), "bad format_version"),
        (lambda p: p.update(kind="MLP"), "unknown model kind 'MLP'"),
        (lambda p: p.update(dtype="int64"), "unsupported dtype"),
        (lambda p: p["config"].update(joint_types="RR"), r"has shape \(27, 3\).*needs \(9, 3\)"),
        (lambda p: p["config"].update(joint_types="RXR"), "stored layout is invalid"),
        (lambda p: p["config"].update(extra=1), "stored layout is invalid"),
        (lambda p: p["parameters"].update(bias=torch.zeros(3)), r"unexpected \['bias'\]"),
        (lambda p: p["parameters"].pop("control_net"), r"missing \['control_net'\]"),
        (
            lambda p: p["parameters"].update(control_net=torch.zeros(27, 3, dtype=torch.int64)),
            "not a floating-point tensor",
        ),
        (
            lambda p: p["parameters"].update(control_net=torch.zeros(27, 3, dtype=torch.float32)),
            "the file says float64",
        ),
        (
            lambda p: p["parameters"].update(control_net=torch.full((27, 3), math.nan, dtype=F64)),
            "NaN/inf",
        ),
        (lambda p: p.update(outputs="banana"), "unknown output layout"),
        (lambda p: p.update(metadata=[1, 2]), "'metadata' must be a dict"),
    ],
)
def test_inconsistent_files_are_refused(tmp_path: Path, change: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_model(_tampered(tmp_path, change))


def test_expected_joint_layout(tmp_path: Path) -> None:
    save_model(random_layer("RRP", 3), tmp_path / "m.pt")
    assert load_model(tmp_path / "m.pt", joint_types="RRP").joint_codes == "RRP"
    with pytest.raises(ValueError, match=r"joint layout 'RRP' \(3 joints\), expected 'RRRR'"):
        load_model(tmp_path / "m.pt", joint_types="RRRR")
    with pytest.raises(ValueError, match="joint layout 'RRP'.*expected 'RRR'"):
        load_model(tmp_path / "m.pt", joint_types=["revolute"] * 3)


def test_save_refuses_bad_input(tmp_path: Path) -> None:
    layer = random_layer("RR", 3)
    with pytest.raises(ValueError, match=r"metadata\['t'\]: unsupported type Tensor"):
        save_model(layer, tmp_path / "m.pt", metadata={"t": torch.zeros(2)})
    with pytest.raises(ValueError, match="keys must be strings"):
        save_model(layer, tmp_path / "m.pt", metadata={1: "a"})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="unsupported model type Linear"):
        save_model(torch.nn.Linear(2, 2, device="meta"), tmp_path / "m.pt")
    with pytest.raises(ValueError, match="is a directory"):
        save_model(layer, tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_model(layer, tmp_path / "no" / "m.pt")
    with torch.no_grad():
        layer.control_net[0, 0] = math.inf
    with pytest.raises(ValueError, match="NaN/inf"):
        save_model(layer, tmp_path / "m.pt")
    assert not (tmp_path / "m.pt").exists()
    with pytest.raises(ValueError, match="joint_lower/joint_upper"):
        joint_limits_from_metadata({"joint_lower": [0.0], "joint_upper": [1.0]}, 2)
    with pytest.raises(ValueError, match="lower < upper"):
        joint_limits_from_metadata({"joint_lower": [1.0], "joint_upper": [0.0]}, 1)


# ============================================================================ data files
@pytest.mark.parametrize("suffix", [".csv", ".npz"])
@pytest.mark.parametrize("k", [3, 12])
def test_data_round_trip_is_exact(tmp_path: Path, suffix: str, k: int) -> None:
    theta = torch.randn(17, 4, generator=gen(), dtype=F64) * 3
    target = torch.randn(17, k, generator=gen(1), dtype=F64) / 7
    path = tmp_path / f"d{suffix}"
    write_data(path, theta, target)
    table = read_data(path, outputs="position" if k == 3 else "pose")
    assert table.joint_columns == ("q1", "q2", "q3", "q4")
    assert table.target_columns == (POSE_COLUMNS if k == 12 else ("x", "y", "z"))
    assert torch.equal(table.theta, theta)
    assert torch.equal(table.target, target)
    assert table.n_samples == 17


def test_csv_written_by_hand_is_read_independently(tmp_path: Path) -> None:
    # extra text columns are ignored; column order in the file does not matter
    rows = [["stamp", "z", "theta_2", "x", "theta_1", "y"]]
    rows += [["a", "0.3", "2", "0.1", "1e-3", "-0.2"], ["b", "3", "-1.5", "1", "4", "2"]]
    path = tmp_path / "d.csv"
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    table = read_data(path)
    assert table.joint_columns == ("theta_1", "theta_2")
    assert table.theta.tolist() == [[1e-3, 2.0], [4.0, -1.5]]
    assert table.target.tolist() == [[0.1, -0.2, 0.3], [1.0, 2.0, 3.0]]


def test_default_columns() -> None:
    cols = ["t", "q2", "q1", "q3", "x1", "y1", "z1"]
    assert default_joint_columns(cols) == ("q1", "q2", "q3")
    assert default_joint_columns(cols, 3) == ("q1", "q2", "q3")
    assert default_joint_columns(["q0", "q1"], 2) == ("q0", "q1")
    assert default_joint_columns(["b", "a", "q1"], 2, joint_names=["a", "b"]) == ("a", "b")
    assert default_joint_columns(["A_JOINT", "b_joint", "x"]) == ("A_JOINT", "b_joint")
    assert default_target_columns(cols) == ("x1", "y1", "z1")
    assert default_target_columns(["X", "Y", "Z", "x1", "y1", "z1"]) == ("X", "Y", "Z")
    lower_pose = [c.lower() for c in POSE_COLUMNS]
    assert default_target_columns(lower_pose, "pose") == tuple(lower_pose)
    with pytest.raises(ValueError, match="cannot tell which columns hold the 4 joint values"):
        default_joint_columns(cols, 4)
    with pytest.raises(ValueError, match="q1..qd"):
        default_joint_columns(["q1", "q3"])  # not consecutive
    with pytest.raises(ValueError, match="pose target columns"):
        default_target_columns(cols, "pose")
    with pytest.raises(ValueError, match="position target columns"):
        default_target_columns(["a", "b"])
    assert parse_columns(" a, b ,c") == ("a", "b", "c")
    with pytest.raises(ValueError, match="repeated"):
        parse_columns("a,a")
    with pytest.raises(ValueError, match="non-empty"):
        parse_columns("a,,b")


@pytest.mark.skipif(not TIAGO.exists(), reason="TIAGo mocap data not present")
def test_tiago_mocap_file_defaults() -> None:
    table = read_data(TIAGO)
    with open(TIAGO, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert table.n_samples == len(rows) == 37
    assert table.joint_columns[0] == "torso_lift_joint"
    assert table.joint_columns[1:] == tuple(f"arm_{i}_joint" for i in range(1, 8))
    assert table.target_columns == ("x1", "y1", "z1")
    assert table.theta[5, 0].item() == float(rows[5]["torso_lift_joint"])
    assert table.target[36, 2].item() == float(rows[36]["z1"])
    other = read_data(TIAGO, target_columns="x4,y4,z4", joint_columns=["arm_1_joint"])
    assert other.theta.shape == (37, 1)
    assert other.target[0, 0].item() == float(rows[0]["x4"])


def _csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "d.csv"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "kw", "message"),
    [
        (
            "q1,q2,x,y,z\n0,1,2,3,4\n0,nan,1,2,3\n",
            {},
            r"line 3 \(data row 1\), column 'q2': 'nan' is not a finite",
        ),
        ("q1,q2,x,y,z\n0,1,2,3,4\n0,inf,1,2,3\n", {}, r"line 3 \(data row 1\), column 'q2'"),
        (
            "q1,q2,x,y,z\n0,1,2,3,4\n0,1,,2,3\n",
            {},
            r"line 3 \(data row 1\), column 'x': '\(empty\)'",
        ),
        (
            "q1,q2,x,y,z\n0,1,2,3,abc\n",
            {},
            r"line 2 \(data row 0\), column 'z': 'abc' is not a number",
        ),
        ("q1,q2,x,y,z\n0,1,2,3,4\n0,1,2,3\n", {}, "line 3 has 4 fields, the header has 5"),
        ("q1,q2,x,y,z\n0,1,2,3,4,5\n", {}, "line 2 has 6 fields"),
        ("q1,q2,x,y,z\n", {}, "no data rows"),
        ("", {}, "is empty"),
        ("0,1,2\n3,4,5\n", {}, "looks like numbers"),
        ("q1,q1,x,y,z\n0,1,2,3,4\n", {}, "repeated column name"),
        ("q1,q2,x,y,z\n0,1,2,3,4\n", {"joint_columns": "q1,q3"}, r"\['q3'\] not found"),
        ("q1,q2,x,y,z\n0,1,2,3,4\n", {"target_columns": "x,y"}, "2 target columns.*needs 3"),
        ("q1,q2,x,y,z\n0,1,2,3,4\n", {"n_joints": 3}, "3 joint values"),
        ("q1,q2,x,y,z\n0,1,2,3,4\n", {"joint_columns": "q1", "n_joints": 2}, "but the model"),
        ("q1,q2,x,y,z\n0,1,2,3,4\n", {"joint_columns": "q1,x"}, "both as joints and as"),
        ("q1,q2,x,y,z\n0,1,2,3,4\n", {"outputs": "pose"}, "12 pose target columns"),
    ],
)
def test_malformed_csv(tmp_path: Path, text: str, kw: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        read_data(_csv(tmp_path, text), **kw)


def test_malformed_npz_and_paths(tmp_path: Path) -> None:
    np.savez(tmp_path / "a.npz", q1=np.zeros((3, 2)), x=np.zeros(3))
    with pytest.raises(ValueError, match="one 1-D array per column"):
        read_data(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", q1=np.zeros(3), x=np.zeros(2))
    with pytest.raises(ValueError, match="has 2 rows"):
        read_data(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", q1=np.array([0.0, np.nan]), x=np.zeros(2), y=np.zeros(2),
             z=np.zeros(2))  # fmt: skip
    with pytest.raises(ValueError, match="column 'q1', data row 1"):
        read_data(tmp_path / "c.npz")
    np.savez(tmp_path / "d.npz", q1=np.array(["a", "b"]), x=np.zeros(2), y=np.zeros(2),
             z=np.zeros(2))  # fmt: skip
    with pytest.raises(ValueError, match="not numeric"):
        read_data(tmp_path / "d.npz")
    np.savez(tmp_path / "e.npz", q1=np.array([{}, {}], dtype=object), x=np.zeros(2))
    with pytest.raises(ValueError, match="allow_pickle=False"):
        read_data(tmp_path / "e.npz")
    (tmp_path / "f.npz").write_text("not a zip")
    with pytest.raises(ValueError, match="not a readable NPZ|allow_pickle"):
        read_data(tmp_path / "f.npz")
    with pytest.raises(ValueError, match="expected a .csv or .npz"):
        read_data(tmp_path / "d.txt")
    with pytest.raises(FileNotFoundError, match="data file not found"):
        read_data(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="contains NaN"):
        write_data(tmp_path / "g.csv", torch.full((2, 2), math.nan), torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"must be \(m, d\) and \(m, k\)"):
        write_data(tmp_path / "g.csv", torch.zeros(2, 2), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="repeated column names"):
        write_data(tmp_path / "g.csv", torch.zeros(2, 1), torch.zeros(2, 3), joint_columns="x")
    assert not os.path.exists(tmp_path / "g.csv")


def test_output_label_must_match_the_model(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_model(KBMapLayer("RR", 3, dtype=torch.float64), path)
    payload = torch.load(path, weights_only=True)
    payload["outputs"] = "pose"  # a 3-output model labelled as a 12-output pose model
    torch.save(payload, path)
    with pytest.raises(ValueError, match="outputs are 'pose'"):
        load_model_file(path)


def test_oversized_layout_fails_before_allocating(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_model(KBMapLayer("RR", 3, dtype=torch.float64), path)
    payload = torch.load(path, weights_only=True)
    payload["config"]["joint_types"] = "R" * 22  # would be a 3^22-point control net
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"needs \(31381059609, 3\)"):
        load_model_file(path)
    payload["config"]["joint_types"] = "RR"
    payload["config"]["alpha"] = True
    torch.save(payload, path)
    with pytest.raises(ValueError, match="alpha"):
        load_model_file(path)
