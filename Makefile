# reclaimer-gateway: the two set-up commands are `make demo` and `make test`.
# Both create .venv with the machine's python3 if it is missing and install what they need.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# MF4 (the `mf4` extra) is tested in an overlay venv on top of .venv: python-can imports
# asammdf on every `import can` when it is installed, which the gateway's start must not pay.
MF4VENV   := $(VENV)/mf4
MF4STAMP  := $(MF4VENV)/.installed

.PHONY: demo test test-quick test-hil test-mf4 lint bench venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,dev,plot,analysis,fleet,face]'
	touch $(STAMP)

venv: $(STAMP)

$(MF4STAMP): $(STAMP)
	test -x $(MF4VENV)/bin/python || $(PYTHON) -m venv $(MF4VENV)
	echo "import site; site.addsitedir('$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')')" \
		> "$$($(MF4VENV)/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/reclaimer-main-venv.pth"
	$(MF4VENV)/bin/python -m pip install --quiet 'asammdf>=7'
	touch $(MF4STAMP)

demo: $(STAMP)
	$(PY) -m gateway demo $(DEMO_ARGS)

# The non-hil suite runs on every core (pytest-xdist), one test file per worker so that a
# file's module and session fixtures (the simulated fleet, the face's gateway) are built once.
XDIST ?= -n auto --dist loadfile

# Everything: the unit/integration suite, then the hil suite on a real kernel vcan bus
# (natively, or in a QEMU guest, or skipped; the last line says which and why).
test: $(STAMP) $(MF4STAMP)
	$(PY) -m pytest -q -m "not hil" $(XDIST) $(PYTEST_ARGS)
	$(MF4VENV)/bin/python -m pytest -q -p no:cacheprovider tests/analysis/test_foreign_inputs.py tests/recording/test_export_formats.py -k mf4
	PY=$(PY) tests/hil/run-hil

# The MF4 tests, with asammdf (the overlay venv).
test-mf4: $(MF4STAMP)
	$(MF4VENV)/bin/python -m pytest -q -p no:cacheprovider tests/analysis/test_foreign_inputs.py tests/recording/test_export_formats.py -k mf4

# Everything but hil (for development).
test-quick: $(STAMP)
	$(PY) -m pytest -q -m "not hil" $(XDIST) $(PYTEST_ARGS)

test-hil: $(STAMP)
	PY=$(PY) tests/hil/run-hil

lint: $(STAMP)
	$(VENV)/bin/ruff check gateway drivers tests bench
	$(VENV)/bin/ruff format --check gateway drivers tests bench
	$(VENV)/bin/mypy

bench: $(STAMP)
	mkdir -p logs/bench
	for f in bench/[a-z]*.py; do \
		name=$$(basename $$f .py); \
		echo "== bench $$name"; \
		$(PY) -m bench.$$name || exit 1; \
	done
	$(PY) -m bench._report

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache .pytest_cache
