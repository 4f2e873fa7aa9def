"""Benchmark harnesses (outside the library: they import ``kbmap_torch`` like a user).

``timing``: the repeat-and-median timer and table formatter the benchmark scripts share;
``ik``: the IK benchmark against pytorch-kinematics and Robotics Toolbox's ``ik_LM``
(``scripts/bench_ik.py``).
The scripts in ``scripts/`` put this folder on ``sys.path``; the tests do so in
``tests/conftest.py``.
"""
