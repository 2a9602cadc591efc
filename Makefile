# bev2pr: `make test` installs into .venv and runs the checks.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.bev2pr-installed
export HF_HUB_OFFLINE := 1
export MPLBACKEND := Agg

.PHONY: install test lint bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# Re-install only when the requirements change (editable install: code changes need nothing).
$(STAMP): pyproject.toml constraints.txt | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]' -c constraints.txt
	touch $(STAMP)

install: $(STAMP)

lint: install
	$(VENV)/bin/ruff check src tests benchmarks

test: lint
	$(VENV)/bin/pytest -q

bench: install
	$(PY) benchmarks/aggregators.py

clean:
	rm -rf $(VENV) build dist src/*.egg-info .pytest_cache .ruff_cache
