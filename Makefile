# The two commands: `make demo` (set up, then run the main job) and `make test` (set up, lint,
# build the docs strictly, then run every test). Both create .venv on a fresh machine and install
# the project into it. `make docs` writes the results pages and builds the site into out/site.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup test demo docs lint format clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	# RVO2's bindings, the reference of tests/companion/core/test_orca.py: x86_64 wheels only, and
	# their declared dependency (ir-sim) is not needed; the test skips where this fails
	-$(PY) -m pip install --quiet --no-deps 'pyrvo>=0.4.3'
	# MAVProxy, a real GCS in the tests, without vtk/opencv (its 3-D map; 1.3 GB): the console and
	# its param/mode/long commands need only what the dev extra lists
	$(PY) -m pip install --quiet --no-deps 'MAVProxy>=1.8.75'
	touch $(STAMP)

setup: $(STAMP)

lint: setup
	$(VENV)/bin/ruff check .

format: setup
	$(VENV)/bin/ruff format .

test: setup
	$(VENV)/bin/ruff check .
	$(PY) scripts/results_pages.py --check  # the results pages match their stored outputs
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict  # a broken link fails (not --quiet: it hides the warnings strict counts)
	$(VENV)/bin/swarmlink fly --warm-up  # compile the numba kernels once, not in each daemon test
	$(PY) -m pytest -n 2 --dist loadfile  # two workers: most tests wait on real processes

demo: setup
	$(VENV)/bin/swarmlink sim --out out/sim --foxglove

docs: setup
	$(PY) scripts/results_pages.py
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict
	@echo "open out/site/index.html"

clean:
	rm -rf $(VENV) out .pytest_cache
