"""Paper experiments, each a function with size arguments (used by tests and scripts).

Outside the library: these modules import ``kbmap_torch`` like a user (the scripts in
``scripts/`` find this folder next to themselves; the tests put ``scripts/`` on ``sys.path``).
Kept free of imports so that ``import paper`` stays cheap; import the modules:

* :mod:`.fig_torus`: the 2R torus, Fig. 1, 2, 5, 6 (batch), 7 (one NLMS step), 9 (unfolding);
* :mod:`.fig_6r`: the 6R arm, Fig. 11 (samples), 12 (noise), 13 (PSOM), 14 (tool adaptation,
  via :mod:`.tool_adaptation`), 15 (Bézier vs spline);
* :mod:`.tool_adaptation`: the Fig. 14 protocol;
* :mod:`.tiago`: calibration on real TIAGo motion-capture data (beyond the paper);
* :mod:`.psom`: the PSOM baseline (Walter & Ritter), the comparison of Fig. 2, 5 and 13;
* :mod:`.paper`: :func:`.paper.run_all` runs everything and writes
  ``results.md``, CSVs and figures (:mod:`.fig_plots`, matplotlib imported lazily);
  ``scripts/reproduce_paper.py`` is its command line.
"""
