# shapegen: two commands on a fresh machine with Python 3.11, pip and make.
#   make demo   installs everything into .venv/ and runs the pipeline on the bundled samples
#   make test   installs what the tests need and runs the whole suite
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
# torch for the trainer: a CPU build by default (the pinned version lies on this project's
# machines; elsewhere the CPU index serves it). Users with GPUs: `pip install .[train]`.
TORCH_SPEC  ?= torch==2.13.0
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
EXTRAS ?= train,ray,slurm,dev
STAMP  := $(VENV)/.installed
JOBS   ?= auto
DEMO_OUT ?= demo_out

.PHONY: install demo test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade "pip>=23.2" "setuptools>=68" wheel
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q "$(TORCH_SPEC)" \
	  || $(BIN)/python -m pip install -q --index-url $(TORCH_INDEX) "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	@touch $(STAMP)
	@echo "installed into $(VENV)/ ($(BIN)/shapegen)"

demo: install
	$(BIN)/shapegen demo --out $(DEMO_OUT)

test: install
	$(BIN)/python -m pytest -n $(JOBS) --timeout=1200 -q tests

bench: install
	@for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache build *.egg-info
