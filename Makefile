# grindstack: the two set-up commands.
#   make run   - bootstrap .venv, then run the whole workflow on the built-in demo (2 cores)
#   make test  - bootstrap .venv, then run the whole test suite (unit + end-to-end + lint)
# Only Python 3.11 is needed on the machine (bpy, Blender as a module, requires 3.11).

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.grindstack-installed
CORES  ?= 2

.PHONY: run test lint venv dryrun report clean-results

venv: $(STAMP)

$(STAMP): requirements.txt pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "grindstack needs Python 3.11 (bpy requires it); found " + sys.version.split()[0] + ": set PYTHON=/path/to/python3.11")'
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip==25.3"
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/snakemake --cores $(CORES) --workflow-profile profiles/default

dryrun: $(STAMP)
	$(BIN)/snakemake -n --workflow-profile profiles/default

report: $(STAMP)
	$(BIN)/snakemake --report results/report.html --workflow-profile profiles/default

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/snakemake --lint --workflow-profile profiles/default
