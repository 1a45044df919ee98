# Two commands do all the set-up on a fresh machine (Python 3.11+ with venv):
#   make run    set up .venv and learn on the simulated bench (the main job)
#   make test   set up .venv and run every test, slow ones included (what CI runs)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# A .venv whose interpreter no longer runs (its Python removed, or upgraded away) is made
# again from scratch: `python3 -m venv` cannot repair it in place, and the stamp alone would
# go on running a dead interpreter. One that runs is kept, whichever Python made it.
ifeq ($(shell $(PY) -c 'print(1)' 2>/dev/null),)
.PHONY: $(STAMP)
VENV_OPTIONS := --clear
endif

$(STAMP): pyproject.toml
	python3 -m venv $(VENV_OPTIONS) $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

.PHONY: run test test-fast setup
setup: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/microbench learn $(ARGS)

test: $(STAMP)
	$(PY) -m pytest -m "slow or not slow" $(ARGS)

test-fast: $(STAMP)
	$(PY) -m pytest $(ARGS)
