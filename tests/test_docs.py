"""The documentation: every how-to page runs, the API reference is complete, the site builds.

* Each page under ``docs/howto/`` (and the python of ``docs/getting-started.md`` and
  ``docs/concepts.md``) is run as a user would: its ```` ```python ```` blocks in order as one
  script, then (how-to pages) its ```` ```bash ```` blocks, in a fresh directory, with this interpreter's ``bin/`` first on
  ``PATH`` (so ``kbmap`` is the installed command). The pages assert what they claim.
  ``<!-- quick: OLD => NEW -->`` lines in a page replace a size by a smaller one for the test;
  each ``OLD`` must occur in the page's code, so a stale replacement fails instead of rotting.
* The API-reference hook (``docs/_hooks/api_reference.py``) finds no public name without a
  docstring and no ``__all__`` entry that does not exist.
* ``mkdocs build --strict`` succeeds (broken links, references, includes and the hook's
  warnings fail it).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
HOWTO_PAGES = sorted((DOCS / "howto").glob("*.md"))
RUN_PAGES = [DOCS / "getting-started.md", DOCS / "concepts.md", *HOWTO_PAGES]

_FENCE = re.compile(r"^```(python|bash)[^\n]*\n(.*?)^```\s*$", re.MULTILINE | re.DOTALL)
_QUICK = re.compile(r"<!--\s*quick:\s*(.*?)\s*=>\s*(.*?)\s*-->")


def code_blocks(page: Path, lang: str) -> list[str]:
    """The page's fenced code blocks of language ``lang``, in order."""
    return [body for kind, body in _FENCE.findall(page.read_text()) if kind == lang]


def quick_version(page: Path, code: str) -> str:
    """``code`` with the page's ``<!-- quick: OLD => NEW -->`` replacements applied."""
    everything = "\n".join(code_blocks(page, "python") + code_blocks(page, "bash"))
    for old, new in _QUICK.findall(page.read_text()):
        assert old in everything, f"{page.name}: quick replacement {old!r} is not in its code"
        code = code.replace(old, new)
    return code


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["MPLBACKEND"] = "Agg"
    env["NO_MKDOCS_2_WARNING"] = "1"  # mkdocs' banner about its next major version
    env.pop("PYTHONPATH", None)
    return env


def run_page(page: Path, workdir: Path) -> subprocess.CompletedProcess[str]:
    """Run a page's python blocks (one script), then its bash blocks, in ``workdir``."""
    workdir.mkdir(parents=True, exist_ok=True)
    py = quick_version(page, "\n\n".join(code_blocks(page, "python")))
    # shell blocks run on the how-to pages only (getting-started's are `make test` itself)
    shell = code_blocks(page, "bash") if page.parent.name == "howto" else []
    sh = quick_version(page, "\n\n".join(shell))
    script = workdir / "page.py"
    script.write_text(py)
    r = subprocess.run(
        [sys.executable, str(script)],
        cwd=workdir,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    if r.returncode != 0 or not sh.strip():
        return r
    s = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", sh],
        cwd=workdir,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    return subprocess.CompletedProcess(
        s.args, s.returncode, r.stdout + "\n$ (bash)\n" + s.stdout, r.stderr + s.stderr
    )


@pytest.fixture(scope="module")
def page_runs(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[str, subprocess.CompletedProcess[str]]:
    tmp = tmp_path_factory.mktemp("doc_pages")
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {p.name: pool.submit(run_page, p, tmp / p.stem) for p in RUN_PAGES}
        return {name: f.result() for name, f in futures.items()}


def test_there_are_how_to_pages() -> None:
    assert len(HOWTO_PAGES) >= 4
    for page in HOWTO_PAGES:
        assert code_blocks(page, "python"), f"{page.name} has no python code to run"


@pytest.mark.parametrize("page", RUN_PAGES, ids=lambda p: p.name)
def test_page_runs(page: Path, page_runs: dict[str, subprocess.CompletedProcess[str]]) -> None:
    r = page_runs[page.name]
    assert r.returncode == 0, f"{page.name} failed:\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
    assert "Traceback" not in r.stderr, r.stderr[-4000:]


def test_getting_started_quickstart_is_the_readme_quickstart() -> None:
    """The quickstart shown on the site and in the README learn the same model the same way."""
    readme = (ROOT / "README.md").read_text()
    site = code_blocks(DOCS / "getting-started.md", "python")[0]
    for line in (
        'robot = load("ur5")',
        'KBMapLayer.from_robot(robot, outputs="pose", dtype=torch.float64)',
        "uniform_in_limits(robot, 1100, shrink=0.3)",
        "layer.fit_exact(theta, robot.pose_features(theta))",
    ):
        assert line in site and line in readme, line


def test_quick_replacement_is_applied() -> None:
    page = DOCS / "howto" / "ik.md"
    if not _QUICK.search(page.read_text()):
        pytest.skip("the IK page has no quick replacement")
    code = "\n".join(code_blocks(page, "python"))
    assert quick_version(page, code) != code


def _hook() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "api_reference", DOCS / "_hooks" / "api_reference.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_api_reference_is_complete() -> None:
    hook = _hook()
    assert hook.check() == []


def test_api_reference_covers_every_public_name() -> None:
    """Every name of every public ``__all__`` is rendered or linked on its module's page."""
    import kbmap_torch

    hook = _hook()
    modules = hook.public_modules()
    assert "kbmap_torch.ik" in modules and "kbmap_torch.robots" in modules
    assert not [m for m in modules if any(p.startswith("_") for p in m.split("."))]
    rendered = {e.target for m in modules for e in hook.entries(m) if e.kind == "render"}
    for name in kbmap_torch.__all__:
        page = hook.page_markdown("kbmap_torch")
        assert f"::: kbmap_torch.{name}" in page or f"[`{name}`]" in page, name
    for m in modules:
        for e in hook.entries(m):
            assert e.kind != "missing", e
            if e.kind == "link":
                assert e.target in rendered, e
    assert "kbmap_torch.layer.KBMapLayer" in rendered
    # a private module's objects are documented on the public package above it
    assert "kbmap_torch.ik.DampedLeastSquaresIK" in rendered


def test_api_check_reports_a_missing_docstring(tmp_path: Path) -> None:
    """The check is not vacuous: an undocumented public function in a module is reported."""
    hook = _hook()
    hook.PACKAGE = "fakepkg"  # the hook's view of a small package written here
    fake = tmp_path / "fakepkg"
    fake.mkdir()
    (fake / "__init__.py").write_text(
        '"""A fake package."""\n\n__all__ = ["documented", "undocumented", "ghost"]\n\n\n'
        'def documented() -> None:\n    """Has one."""\n\n\ndef undocumented() -> None:\n    pass\n'
    )
    sys.path.insert(0, str(tmp_path))
    try:
        problems = hook.check()
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("fakepkg", None)
    text = "\n".join(problems)
    assert "fakepkg.undocumented" in text and "no docstring" in text
    assert "'ghost'" in text
    assert "fakepkg.documented" not in text


def test_benchmark_outputs_are_all_on_the_site() -> None:
    page = (DOCS / "benchmarks.md").read_text()
    for txt in sorted((DOCS / "benchmarks").glob("*.txt")):
        assert f'--8<-- "docs/benchmarks/{txt.name}"' in page, txt.name


def test_citation_and_changelog_name_this_version() -> None:
    import yaml

    import kbmap_torch

    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["version"] == kbmap_torch.__version__
    assert cff["license"] == "Apache-2.0"
    paper = cff["preferred-citation"]
    assert paper["title"] == "Kinematic Bézier Maps"
    assert [a["family-names"] for a in paper["authors"]] == [
        "Ulbrich",
        "Ruiz de Angulo",
        "Torras",
        "Asfour",
        "Dillmann",
    ]
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert re.search(
        rf"^## {re.escape(kbmap_torch.__version__)} - \d{{4}}-\d\d-\d\d$", changelog, re.M
    )


def test_every_third_party_licence_is_listed() -> None:
    """A licence file shipped beside data is named in the README and on the licences page."""
    readme = (ROOT / "README.md").read_text()
    page = (DOCS / "licences.md").read_text()
    found = sorted((ROOT / "kbmap_torch").rglob("LICENSE*"))
    assert found, "the TIAGo data's licence is missing"
    for lic in found:
        rel = lic.relative_to(ROOT).as_posix()
        assert rel in readme, f"README does not list {rel}"
        assert rel in page, f"docs/licences.md does not list {rel}"


def test_site_builds_strict(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-6000:]
    api = tmp_path / "site" / "api" / "kbmap_torch.layer" / "index.html"
    assert api.exists()
    assert "fit_exact" in api.read_text()
