"""Optional compiled code (C on the CPython API only, built at install when a C compiler is
there; every user falls back to a numpy route if a module here is missing).

``_rls_kernel``: the single-sample step of :class:`kbmap_torch.RecursiveLeastSquares`
(``_rls_kernel.c``; tested against the numpy step in tests/test_rls_kernel.py).
"""
