# shapegen: two commands on a fresh machine with Python 3.11, pip and make.
#   make demo   installs everything into .venv/ and runs the pipeline on the bundled samples
#   make test   installs what the tests need and runs the whole suite
# Installs come from requirements.lock (exact versions of every package in .venv/), so a fresh
# clone gets what CI tested. `make lock` rewrites it from pyproject.toml's ranges;
# `make test-latest` tries the newest versions those ranges allow in a separate venv.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
# torch for the trainer: a CPU build by default (requirements.in pins it; the pinned version
# lies on this project's machines, elsewhere the CPU index serves it). GPU users: `pip install
# .[train]` in their own environment picks the build for their platform.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
EXTRAS ?= train,ray,slurm,dev
LOCK   := requirements.lock
STAMP  := $(VENV)/.installed
JOBS   ?= auto
DEMO_OUT ?= demo_out
LATEST := .venv-latest
PIP_TOOLS ?= pip-tools==7.7.0

.PHONY: install demo test test-latest lock bench clean

install: $(STAMP)

# pip's own resolver, fed the lock: every version is exact, so nothing newer slips in, and
# the package itself goes in without touching its dependencies. (`pip check` is not used: it
# calls bpy's wheel "not supported on this platform" although it installs and runs.)
$(STAMP): pyproject.toml Makefile $(LOCK)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q $$(grep -E '^(pip|setuptools|wheel)==' $(LOCK))
	$(BIN)/python -m pip install -q -r $(LOCK) \
	  || $(BIN)/python -m pip install -q --extra-index-url $(TORCH_INDEX) -r $(LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)
	@echo "installed into $(VENV)/ ($(BIN)/shapegen) from $(LOCK)"

# Rewrites requirements.lock: pyproject.toml's ranges (all extras) plus requirements.in's pins,
# resolved by pip-tools (pip's own resolver, so it sees the same indexes and local wheels as
# `pip install`). Commit the result.
lock:
	rm -rf .venv-lock && $(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install -q "$(PIP_TOOLS)"
	.venv-lock/bin/pip-compile -q --allow-unsafe --strip-extras --no-emit-index-url \
	  --no-emit-find-links --no-emit-trusted-host --extra $(EXTRAS) -o $(LOCK) \
	  pyproject.toml requirements.in
	rm -rf .venv-lock
	@echo "$(LOCK): $$(grep -cE '^[A-Za-z0-9]' $(LOCK)) packages"

# The newest versions pyproject.toml's ranges allow, in a venv of their own, against the fast
# tests (no Cycles renders): finds an upstream release that breaks us before a user does.
test-latest:
	rm -rf $(LATEST) && $(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q --upgrade pip setuptools wheel
	$(LATEST)/bin/python -m pip install -q $$(grep -E '^torch==' requirements.in)
	$(LATEST)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -e ".[$(EXTRAS)]"
	$(LATEST)/bin/python -m pip list --format=freeze > $(LATEST)/versions.txt
	@echo "newest allowed versions: $(LATEST)/versions.txt"
	$(LATEST)/bin/python -m pytest -n $(JOBS) --dist loadgroup --timeout=1200 -q -m "not slow" tests

demo: install
	$(BIN)/shapegen demo --out $(DEMO_OUT)

test: install
	$(BIN)/python -m pytest -n $(JOBS) --dist loadgroup --timeout=1200 -q tests

# Every benchmark (benchmarks/*.py but BENCH_SKIP; gpu_table.py runs from benchmarks/gpu.sh),
# its output shown as it runs and kept in $(BENCH_LOGS)/; then each one's "BENCH" line: its
# figure beside its baseline, both measured in that same run.
# (synthetic.py is no benchmark: the box dataset the others and the tests import)
BENCH_SKIP ?= gpu_table synthetic
BENCH_LOGS ?= .bench
bench: install
	@mkdir -p $(BENCH_LOGS); rc=0; \
	for b in benchmarks/*.py; do n=$$(basename $$b .py); \
	  case " $(BENCH_SKIP) " in *" $$n "*) continue;; esac; \
	  echo "== $$b"; \
	  { $(BIN)/python $$b; echo $$? > $(BENCH_LOGS)/$$n.rc; } 2>&1 | tee $(BENCH_LOGS)/$$n.log; \
	  [ "$$(cat $(BENCH_LOGS)/$$n.rc)" = 0 ] || { echo "== $$b failed"; rc=1; }; \
	done; \
	echo; echo "== each benchmark's figure beside its baseline (same run)"; \
	for b in benchmarks/*.py; do n=$$(basename $$b .py); \
	  case " $(BENCH_SKIP) " in *" $$n "*) continue;; esac; \
	  grep -h '^BENCH ' $(BENCH_LOGS)/$$n.log 2>/dev/null \
	    || echo "BENCH $$n: no BENCH line (see its output in $(BENCH_LOGS)/$$n.log)"; \
	done; exit $$rc

clean:
	rm -rf $(VENV) $(LATEST) .venv-lock $(DEMO_OUT) .pytest_cache build *.egg-info
