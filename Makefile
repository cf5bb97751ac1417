# Two commands on a fresh machine: `make demo` and `make test`. Each sets up what it needs:
# the demo only ipmap's core (quick), the tests everything (test tools, Ray, CPU torch).
VENV ?= .venv
PY := $(VENV)/bin/python
CORE := $(VENV)/.ipmap-core
FULL := $(VENV)/.ipmap-full

.PHONY: setup setup-full demo test test-quick lint typecheck docs bench clean

# The C sources too: a stale kernel library would otherwise outlive an edit of its source.
CSRC := ipmap/fusion/_cfusion.c ipmap/maps/_cmaps.c ipmap/formats/_ctext.c ipmap/formats/_cpng.c

$(CORE): pyproject.toml setup.py scripts/setup.sh $(CSRC)
	@VENV=$(VENV) bash scripts/setup.sh core

$(FULL): pyproject.toml setup.py scripts/setup.sh $(CSRC)
	@VENV=$(VENV) bash scripts/setup.sh full

setup: $(CORE)

setup-full: $(FULL)

demo: $(CORE)
	$(VENV)/bin/ipmap demo -o demo_out
	@echo
	@echo "ipmap is installed in $(VENV). To type 'ipmap ...' as the README does, first run:"
	@echo "    source $(VENV)/bin/activate"
	@echo "(or call $(VENV)/bin/ipmap directly). Then, for example: ipmap --help"

# What reviewers check, in order of speed: lint and format, types, the tests (both cores),
# the documentation site.
test: $(FULL)
	$(MAKE) --no-print-directory lint typecheck
	$(PY) -m pytest tests -p no:cacheprovider -n 2 --durations=5
	$(MAKE) --no-print-directory docs

# The tests without those marked slow (training, Ray, the 3-D ESDF fidelity test).
test-quick: $(FULL)
	$(PY) -m pytest tests -p no:cacheprovider -n 2 -m "not slow"

lint: $(FULL)
	$(VENV)/bin/ruff check setup.py ipmap cli tests bench examples docs
	$(VENV)/bin/ruff format --check setup.py ipmap cli tests bench examples docs

# Settings in pyproject.toml ([tool.mypy]).
typecheck: $(FULL)
	$(VENV)/bin/mypy ipmap cli

# The documentation site, strict: a broken link, anchor or include fails the build. `python -m`
# puts the checkout first on the path, so the CLI reference documents this tree's commands.
# NO_MKDOCS_2_WARNING: mkdocs-material's banner about MkDocs 2.0, which the pin below 2 avoids.
docs: $(FULL)
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict --quiet -d build/site

bench: $(FULL)
	$(PY) bench/bench_fusion.py --repeats 3
	$(PY) bench/bench_iplanner_job.py --repeats 3
	$(PY) bench/bench_bags.py
	$(PY) bench/bench_costmap.py
	$(PY) bench/bench_dataset.py
	$(PY) bench/bench_project.py

clean:
	rm -rf demo_out project_out out .pytest_cache .mypy_cache
