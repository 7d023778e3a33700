# `make test` and `make train` each set up .venv on a fresh machine first.
# torch==2.13.0 is installed before the package: it is the CPU build on this
# machine's disk, and the package's own range (torch>=2.11) accepts it, so pip
# never pulls a multi-GB CUDA build.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install test train bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q tests

train: install
	$(PY) train.py $(ARGS)

bench: install
	$(PY) -m safe_torchrl.bench.projection $(ARGS)

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
