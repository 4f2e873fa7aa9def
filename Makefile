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
pytest: $(STAMP)
	KBMAP_WHEEL_TORCH='$(TORCH)' $(PY) -m pytest -q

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
