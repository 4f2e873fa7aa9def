# Two commands do everything on a fresh machine:
#   make test   -- create .venv if needed, install the package with its test extras, lint, type-check, test
#   make demo   -- the same set-up, then learn a shipped arm, report errors, solve IK, write a figure
#   make docs   -- build the documentation site into site/ (strict: any warning fails)
# Override the torch requirement with e.g. `make test TORCH='torch==2.14.1'`.
PYTHON ?= python3
VENV   ?= .venv
TORCH  ?= torch==2.13.0
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell echo '$(TORCH)' | tr -c 'A-Za-z0-9._-' '_')
DEMO_OUT ?= demo_out
LINT_PATHS := $(wildcard kbmap_torch tests scripts examples docs/_hooks)

.PHONY: test demo docs lint typecheck pytest install clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml kbmap_torch/_ext/_rls_kernel.c | $(VENV)/bin/python
	$(PY) -m pip install --quiet --disable-pip-version-check "$(TORCH)"
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[test,plot,progress,robots,docs,wheel]"
	@rm -f $(VENV)/.installed-*
	@touch $@

install: $(STAMP)

lint: $(STAMP)
	$(PY) -m ruff check $(LINT_PATHS)
	$(PY) -m ruff format --check $(LINT_PATHS)
	$(VENV)/bin/lint-imports

typecheck: $(STAMP)
	$(PY) -m mypy

# The suite includes the docs build (tests/test_docs.py) and the wheel smoke test
# (tests/test_wheel.py), which installs $(TORCH) into a fresh venv outside the checkout.
# Random order (pytest-randomly; the seed is printed first, `make test SEED=N` repeats an order);
# KBMAP_REQUIRE_COMPILED_STEP=1: here the optional C extension must have been built.
SEED ?=
ifeq ($(SEED),)
SEED := $(shell od -An -N4 -tu4 /dev/urandom | tr -d ' ')
endif
pytest: $(STAMP)
	@echo "test order: pytest-randomly seed $(SEED) (make test SEED=$(SEED) repeats it)"
	KBMAP_WHEEL_TORCH='$(TORCH)' KBMAP_REQUIRE_COMPILED_STEP=1 $(PY) -m pytest -q \
		-p randomly --randomly-seed=$(SEED)

# The numerically sensitive tests (exactness, fits, IK accuracy, the executed doc pages) again on
# other BLAS / ATen code paths than this CPU's default: the bounds must follow from the numerics,
# not from one machine (issue 23). .ci/run runs it after `make test`. Each setting keeps its own
# torch.compile cache (kernels compiled for one CPU capability do not build under another).
NUMERICS_TESTS := tests/test_basis.py tests/test_layer.py tests/test_dense_paths.py \
	tests/test_tensor_train.py tests/test_online.py tests/test_rls_kernel.py tests/test_blas.py \
	tests/test_so3.py tests/test_robots.py tests/test_guards_fit.py tests/test_guards_pose.py \
	tests/test_ik.py tests/test_small_paths.py tests/test_tracking_step.py tests/test_ik_steps.py \
	tests/test_calibration.py tests/test_calibration_unit.py tests/test_calibration_tilt.py \
	tests/test_evaluation.py tests/test_psom.py tests/test_tiago.py tests/test_docs.py \
	tests/test_fast_kinematics.py tests/test_calibration_export.py tests/test_calibration_stages.py
NUMERICS_SETTINGS := MKL_CBWR=COMPATIBLE MKL_CBWR=AVX2 ATEN_CPU_CAPABILITY=default
.PHONY: test-numerics
test-numerics: $(STAMP)
	@set -e; for s in $(NUMERICS_SETTINGS); do \
		echo "== $$s (pytest-randomly seed $(SEED))"; \
		env $$s TORCHINDUCTOR_CACHE_DIR=$(CURDIR)/.cache/inductor-$$s $(PY) -m pytest -q -p randomly --randomly-seed=$(SEED) -m "not slow" -k "not bench_script and not quick_runs and not latency_rows and not site_builds_strict" $(NUMERICS_TESTS); \
	done

test: lint typecheck pytest

demo: $(STAMP)
	$(PY) -m kbmap_torch.cli demo --out $(DEMO_OUT)

docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict

# Mutation testing of the core modules (not part of `make test`). The full scan is ~13 000
# mutants, hours on this 2-core machine; so by default each module's mutants are generated in
# full and a fixed-seed random sample of SAMPLE of them per module is run (~30 min, measured in
# docs/benchmarks/mutation.txt), the score printed as killed / checked with a 95% interval.
# `make mutation FULL=1` runs every mutant; `make mutation GROUPS=fit` one group
# (scripts/mutation.py --list names them). The summary goes to mutants/summary.txt
# (docs/benchmarks/mutation.txt is a judged copy).
SAMPLE ?= 40
.PHONY: mutation
mutation: $(STAMP)
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[mutation]"
	nice -n 10 $(PY) scripts/mutation.py $(GROUPS) $(if $(FULL),--full,--sample $(SAMPLE)) \
		--out mutants/summary.txt

clean:
	rm -rf $(VENV) $(DEMO_OUT) site build dist .pytest_cache .mypy_cache .ruff_cache
