"""The package as users get it: sdist and wheel built, checked, installed and run elsewhere.

1. ``python -m build`` the sdist, and the wheel *from the sdist* (so a file missing from the
   sdist fails here too);
2. ``twine check --strict`` both, ``check-wheel-contents`` the wheel; the wheel carries the
   URDFs, the data set with its licence, ``py.typed``, the project's ``LICENSE`` and the compiled
   RLS step (a platform wheel; the sdist carries its C source);
3. a fresh virtual environment in a temporary directory (outside the checkout), torch
   installed into it as ``make`` installs it (``$KBMAP_WHEEL_TORCH``, which the Makefile sets
   from its ``TORCH`` variable; default: this interpreter's torch version), then the wheel;
4. from another temporary directory: ``examples/quickstart.py --quick`` and
   ``kbmap demo --quick``, and the imported package must be the installed one.

About a minute and a half on a quiet 2-core machine, most of it installing torch.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _torch_requirement() -> str:
    import torch

    return os.environ.get("KBMAP_WHEEL_TORCH") or f"torch=={torch.__version__.split('+')[0]}"


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"
    return env


def _run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout
    )
    assert r.returncode == 0, (
        f"{' '.join(map(str, cmd))} failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    )
    return r


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("dist")
    _run([sys.executable, "-m", "build", "--outdir", out, ROOT], cwd=out)
    (sdist,) = out.glob("*.tar.gz")
    (wheel,) = out.glob("*.whl")
    return {"sdist": sdist, "wheel": wheel}


def test_dist_checks_pass(dist: dict[str, Path]) -> None:
    _run([sys.executable, "-m", "twine", "check", "--strict", dist["sdist"], dist["wheel"]], ROOT)
    _run([sys.executable, "-m", "check_wheel_contents", dist["wheel"]], ROOT)


def test_dist_contents(dist: dict[str, Path]) -> None:
    import kbmap_torch

    version = kbmap_torch.__version__
    # a platform wheel: it carries the compiled RLS step (kbmap_torch/_ext/_rls_kernel.c)
    tag = sys.implementation.cache_tag.replace("cpython-", "cp")
    assert dist["wheel"].name.startswith(f"kbmap_torch-{version}-{tag}-{tag}-")
    names = set(zipfile.ZipFile(dist["wheel"]).namelist())
    assert [n for n in names if n.startswith("kbmap_torch/_ext/_rls_kernel.") and n.endswith(".so")]
    assert "kbmap_torch/_ext/_rls_kernel.pyi" in names
    for shipped in (
        "kbmap_torch/py.typed",
        "kbmap_torch/robots/data/ur5.urdf",
        "kbmap_torch/datasets/tiago_mocap/protocol.yaml",
        "kbmap_torch/datasets/tiago_mocap/SOURCE.md",
        "kbmap_torch/datasets/tiago_mocap/LICENSE-figaroh-plus.txt",
        f"kbmap_torch-{version}.dist-info/licenses/LICENSE",
    ):
        assert shipped in names, f"the wheel lacks {shipped}"
    assert not [n for n in names if n.startswith(("tests/", "docs/", "scripts/"))]
    metadata = zipfile.ZipFile(dist["wheel"]).read(f"kbmap_torch-{version}.dist-info/METADATA")
    assert b"License-Expression: Apache-2.0" in metadata
    assert b"Classifier: Typing :: Typed" in metadata
    members = {m.split("/", 1)[1] for m in tarfile.open(dist["sdist"]).getnames() if "/" in m}
    for f in ("LICENSE", "CHANGELOG.md", "CITATION.cff", "mkdocs.yml", "tests/test_docs.py", "kbmap_torch/_ext/_rls_kernel.c"):  # fmt: skip
        assert f in members, f"the sdist lacks {f}"


def test_installed_wheel_runs_outside_the_checkout(dist: dict[str, Path], tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", venv], tmp_path)
    py = venv / "bin" / "python"
    # --no-compile: byte-compiling torch's sources would be most of the install time
    pip = [py, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-compile"]
    _run([*pip, _torch_requirement()], tmp_path)
    _run([*pip, dist["wheel"]], tmp_path)

    work = tmp_path / "work"
    work.mkdir()
    where = _run([py, "-c", "import kbmap_torch as k; print(k.online.compiled_step_available()); print(k.__file__)"], work)  # fmt: skip
    compiled, path = where.stdout.split()
    assert compiled == "True"  # the wheel's compiled RLS step imports outside the checkout
    installed = Path(path).resolve()
    assert installed.is_relative_to(venv.resolve()), installed
    assert not installed.is_relative_to(ROOT)

    shutil.copy(ROOT / "examples" / "quickstart.py", work / "quickstart.py")
    with ThreadPoolExecutor(max_workers=2) as pool:  # independent: run them side by side
        quick_f = pool.submit(_run, [py, "quickstart.py", "--quick"], work)
        demo_f = pool.submit(
            _run, [venv / "bin" / "kbmap", "demo", "--quick", "--out", work / "demo"], work
        )
        quick, demo = quick_f.result(), demo_f.result()
    assert "identical outputs: True" in quick.stdout, quick.stdout
    assert "verified on the true chain" in demo.stdout, demo.stdout
    assert (work / "demo" / "report.json").is_file()
    assert (work / "demo" / "model.pt").is_file()
