# One entry point for setting up, testing and running the demo.
#   make test   install everything (L4CasADi too) into .venv and run the whole test suite
#   make demo   install and run the main demo
#   make docs   build the documentation site strictly (see the docs targets below)
#   make test-acados-source   the whole suite on acados built from source ($ACADOS_SOURCE_DIR,
#               else ../shared/vendor/acados v0.6.0 where present, else it says it skips)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.l4acados-installed
PYTEST_ARGS ?=

.PHONY: install test test-acados-source demo lint l4casadi clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[all]"
	@# comma-deps-acados also writes a slimmed casadi (built for CPython 3.12) into
	@# site-packages/casadi: put the real casadi wheel back on top of it.
	$(BIN)/python -m pip install --quiet --force-reinstall --no-deps -c constraints.txt casadi
	touch $(STAMP)

test: install l4casadi
	$(BIN)/python -m pytest -n 2 --dist loadfile $(PYTEST_ARGS)

test-acados-source:
	PYTHON=$(PYTHON) scripts/test_acados_source.sh $(PYTEST_ARGS)

demo: install
	$(BIN)/l4acados demo

# L4CasADi, the comparison peer of `l4acados bench nn` (builds against the installed CPU torch;
# about a minute). Without it the NN benchmark and its test leave L4CasADi out.
l4casadi: install
	scripts/install_l4casadi.sh $(BIN)/python

lint: install
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf .cache build dist outputs benchmarks/results .venv-acados-source site site-check

# Documentation (MkDocs + Material + mkdocstrings, sources in docs/, config mkdocs.yml):
#   make docs         build site/ strictly: broken links, unknown references and public names
#                     without a docstring fail the build
#   make docs-serve   serve the site with live reload on http://127.0.0.1:8000
#   make docs-check   render the main pages in headless Chromium (Debian's package, installed
#                     when missing) into site-check/*.png and check navigation, maths and the
#                     API page of ResidualLearningMPC (site-check/report.md)
.PHONY: docs docs-serve docs-check
DOCS_ENV := NO_MKDOCS_2_WARNING=1

docs: install
	$(DOCS_ENV) $(BIN)/mkdocs build --strict

docs-serve: install
	$(DOCS_ENV) $(BIN)/mkdocs serve

docs-check: docs
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "docs-check: installing Debian's chromium"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium; }
	$(BIN)/python docs/_tools/check_site.py --site site --out site-check
