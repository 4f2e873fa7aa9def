"""Suite-wide rules (issue 23): every test draws its random numbers from its own seeded
generator, so that it checks the same thing alone, in the full suite and in any order.

`make test` runs the tests in a random order (pytest-randomly; the seed is printed at the top,
``-p randomly -p "randomly_seed=N"`` repeats an order). The fixture below fails a test that
changed torch's or numpy's global random state, i.e. drew from the global RNG directly or
through a library call without a ``generator`` / ``seed`` argument: such a test's inputs
depend on which tests ran before it. A test that must use the global RNG (a doc page that
seeds it itself, as a user would) is marked ``@pytest.mark.global_rng``; its change is undone.
A test that leaves torch's thread count changed fails too (summation order depends on it).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

# The benchmark harnesses (scripts/bench/) live outside the package and import it like a user;
# the scripts find them next to themselves, the tests here.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "global_rng: the test seeds and uses the global RNG itself (its state is restored after)",
    )
    # pytest-randomly shuffles the order; its re-seeding of numpy's global RNG before every
    # test would hide (and trip) the check below, which makes that re-seeding unnecessary.
    if hasattr(config.option, "randomly_reset_seed"):
        config.option.randomly_reset_seed = False


@pytest.fixture(autouse=True)
def _no_global_rng(request: pytest.FixtureRequest) -> Iterator[None]:
    torch_state = torch.random.get_rng_state()
    np_state = np.random.get_state()
    threads = torch.get_num_threads()
    yield
    if torch.get_num_threads() != threads:  # blocked sums depend on it: later tests would too
        now = torch.get_num_threads()
        torch.set_num_threads(threads)
        pytest.fail(
            f"{request.node.nodeid} left torch's thread count at {now} (was {threads}): "
            "restore it (try/finally)",
            pytrace=False,
        )
    changed = [
        name
        for name, same in (
            ("torch", torch.equal(torch.random.get_rng_state(), torch_state)),
            ("numpy", _same_np_state(np.random.get_state(), np_state)),
        )
        if not same
    ]
    if request.node.get_closest_marker("global_rng") is not None:
        torch.random.set_rng_state(torch_state)
        np.random.set_state(np_state)
        return
    if changed:
        torch.random.set_rng_state(torch_state)
        np.random.set_state(np_state)
        pytest.fail(
            f"{request.node.nodeid} drew from {' and '.join(changed)}'s global random state: "
            "pass a seeded torch.Generator / numpy Generator (or the function's seed argument), "
            "so that the test checks the same inputs alone and in any order",
            pytrace=False,
        )


def _same_np_state(a: tuple, b: tuple) -> bool:
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and tuple(a[2:]) == tuple(b[2:])
