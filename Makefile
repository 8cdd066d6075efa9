# Two entry points for people (README): `make demo` and `make test`.
# Both create .venv from pyproject.toml on first use and refresh it when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install --quiet --upgrade pip
	@$(PY) -m pip install --quiet -e '.[test,sim,viz,cluster]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rockstep run --sim --clock sim --report reports/demo

test: $(STAMP)
	$(PY) -m pytest

clean:
	rm -rf $(VENV) reports .pytest_cache
