# Viscera developer entry points. Needs: python3 (>= 3.10, with venv), cargo, a C linker.
#   make test    bootstrap .venv, build the extension, install Debian's chromium if missing (the
#                viewer's browser test), run the Rust and the Python tests (CI runs this)
#   make run     bootstrap, build, run `viscera demo` (the reduced liver in the browser viewer)
#   make bench   bootstrap, build, install requirements/bench.txt (SfePy), run benchmarks/*.py
#   make wheel   build a release wheel into target/wheels
#   make clean   remove .venv, the in-place extension and caches (keeps cargo's target/)

SHELL := bash
.SHELLFLAGS := -euo pipefail -c
.DEFAULT_GOAL := test
MAKEFLAGS += --no-builtin-rules

PYTHON ?= python3
VENV := .venv
VENV_ABS := $(abspath $(VENV))
PY := $(VENV)/bin/python
REQUIREMENTS := requirements/dev.txt
# The stamp is named after the requirements' hash: editing the file re-installs, nothing else does.
REQ_HASH := $(shell sha256sum $(REQUIREMENTS) | cut -c1-16)
REQ_STAMP := $(VENV)/.requirements-$(REQ_HASH).stamp
# Benchmark-only extras (the SfePy peer), installed by `make bench` only; same stamp scheme.
BENCH_REQUIREMENTS := requirements/bench.txt
# Constraints for the isolated build environments of sdists (SfePy needs scikit-build < 1).
BENCH_BUILD_CONSTRAINTS := requirements/bench-build.txt
BENCH_HASH := $(shell cat $(BENCH_REQUIREMENTS) $(BENCH_BUILD_CONSTRAINTS) | sha256sum | cut -c1-16)
BENCH_STAMP := $(VENV)/.bench-requirements-$(BENCH_HASH).stamp

# Same interpreter for maturin and for any cargo build of pyo3, so cargo does not rebuild pyo3
# because its build configuration changed.
export PYO3_PYTHON := $(VENV_ABS)/bin/python
export VIRTUAL_ENV := $(VENV_ABS)
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: test run bench build venv wheel clean chromium

$(PY):
	$(PYTHON) -m venv $(VENV)

$(REQ_STAMP): $(REQUIREMENTS) | $(PY)
	rm -f $(VENV)/.requirements-*.stamp
	$(PY) -m pip install --quiet -r $(REQUIREMENTS)
	touch $@

venv: $(REQ_STAMP)

# A failed install (SfePy builds from source) is not fatal: no stamp is written, so the next
# `make bench` retries, and the benchmark reports "SfePy: not installed".
$(BENCH_STAMP): $(BENCH_REQUIREMENTS) $(BENCH_BUILD_CONSTRAINTS) $(REQ_STAMP)
	rm -f $(VENV)/.bench-requirements-*.stamp
	if PIP_CONSTRAINT=$(abspath $(BENCH_BUILD_CONSTRAINTS)) $(PY) -m pip install --quiet -r $(BENCH_REQUIREMENTS); \
	then touch $@; \
	else echo "warning: installing $(BENCH_REQUIREMENTS) failed; benchmarks run without SfePy" >&2; fi

# Always handed to maturin: cargo decides what is stale (a no-op build takes a second or two).
# Not --quiet: cargo's own progress (a bar on a terminal, a "Compiling" line per crate in a log)
# is what shows a first build moving.
build: venv
	@echo "make build: the Rust extension (release). A first build compiles about 200 crates:" \
	  "5-10 min on 2 cores (longer on a busy machine); later builds take seconds. Cargo's progress follows."
	@start=$$(date +%s); PIP_QUIET=1 $(VENV)/bin/maturin develop --release; \
	  echo "make build: done in $$(( $$(date +%s) - start )) s"

# Debian's chromium for tests/test_viewer_browser.py (reused when present; never a downloaded browser).
chromium:
	bash .ci/install-chromium

test: build chromium
	cargo test --workspace --release
	$(PY) -m pytest -q

run: build
	$(VENV)/bin/viscera demo

bench: $(BENCH_STAMP) build
	@shopt -s nullglob; files=(benchmarks/*.py); \
	if (( $${#files[@]} == 0 )); then echo "no benchmarks/*.py yet"; exit 0; fi; \
	for f in "$${files[@]}"; do echo "== $$f"; $(PY) "$$f"; done

wheel: venv
	$(VENV)/bin/maturin build --release --out target/wheels

clean:
	rm -rf $(VENV) .pytest_cache python/viscera/_core*.so
	find python tests -name __pycache__ -type d -prune -exec rm -rf {} +
