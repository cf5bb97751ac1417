# Two commands on a fresh machine: `make demo` and `make test`. Each sets up what it needs.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ipmap-installed

.PHONY: setup demo test lint bench clean

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ipmap demo -o demo_out

test: $(STAMP)
	$(PY) -m pytest tests -p no:cacheprovider --durations=5

lint: $(STAMP)
	$(VENV)/bin/ruff check ipmap cli tests bench examples

bench: $(STAMP)
	$(PY) bench/bench_fusion.py --repeats 3
	$(PY) bench/bench_iplanner_job.py --repeats 3
	$(PY) bench/bench_bags.py
	$(PY) bench/bench_costmap.py
	$(PY) bench/bench_dataset.py
	$(PY) bench/bench_project.py

clean:
	rm -rf demo_out .pytest_cache
