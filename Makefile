# The two commands users run: `make demo` and `make test`. Both create .venv when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
DEMO_DIR ?= demo-run

.PHONY: demo test test-slow test-all lint bench venv clean

# Exact versions from constraints.txt; every extra, so that demo, tests and lint all have what they need.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e '.[all]'
	touch $(STAMP)

venv: $(STAMP)

# Quick suite (slow tests deselected by pyproject's addopts).
test: $(STAMP)
	$(PY) -m pytest -q

# Only the slow end-to-end tests.
test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow; rc=$$?; if [ $$rc -eq 5 ]; then exit 0; else exit $$rc; fi

test-all: $(STAMP)
	$(PY) -m pytest -q -m ''

# ruff (lint + format check) and mypy, configured in pyproject.toml.
lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src
	$(VENV)/bin/mypy src

demo: $(STAMP)
	$(VENV)/bin/arthrosplat demo $(DEMO_DIR)

# Every benchmark that needs only --json. Left out: gsplat_parity (CUDA), and those that take prepared
# inputs (paper_table, annotation, measure_calibration: trial folders; real_data converts local copies),
# and output_identity (a refactor check: digests before and after);
# their commands are in docs/ and benchmarks/results/.
bench: $(STAMP)
	mkdir -p bench-out
	@for script in benchmarks/*.py; do \
		name=$$(basename $$script .py); \
		case $$name in _*|gsplat_parity|paper_table|real_data|annotation|measure_calibration|output_identity) continue;; esac; \
		echo "== $$script"; \
		$(PY) $$script --json bench-out/$$name.json || exit 1; \
	done

clean:
	rm -rf $(VENV) $(DEMO_DIR) bench-out
