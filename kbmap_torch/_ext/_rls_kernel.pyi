"""Type stub of the compiled single-sample RLS step (``kbmap_torch/_ext/_rls_kernel.c``)."""

from typing import Any

ST_OK: int
ST_THETA: int
ST_TARGET: int
ST_OVERFLOW: int
ST_DEFINITE: int

class Stepper:
    def __init__(
        self,
        pb: Any,
        u: Any,
        net: Any,
        e: Any,
        g: Any,
        w: Any,
        basis: Any,
        forgetting: float,
        dsymv: Any,
        dgemv: Any,
    ) -> None: ...
    def step(
        self, theta: Any, target: Any, r: int, sigma: float, param: Any, /
    ) -> tuple[int, float, float, float]: ...
    def step_row(
        self, target: Any, r: int, sigma: float, param: Any, /
    ) -> tuple[int, float, float, float]: ...
