# shapdrive: `make demo` and `make test` do all set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
MODELS := data/models

.PHONY: install test lint demo bench models sample clean

install: $(STAMP)

# The CPU build of torch 2.13.0 lies on this machine's disk: install it first, so that
# the project's torch range is already satisfied and pip fetches no CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

DEMO := out/demo

demo: install
	$(BIN)/shapdrive demo --out $(DEMO)

# The shipped sample drive file (tests and the demo use it).
sample: install
	$(BIN)/shapdrive record --model $(MODELS)/dqn_paper.zip --drives 40 --seed 0 \
		--out data/drives --name sample --overwrite

bench: install
	@for f in bench/*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

# Re-create the shipped models and their evaluation table (about 4 min a model).
models: install
	$(BIN)/shapdrive train --reward paper --seed 0 --out $(MODELS)/dqn_paper.zip
	$(BIN)/shapdrive train --reward safe-gap --seed 0 --out $(MODELS)/dqn_safe_gap.zip
	$(BIN)/shapdrive evaluate --episodes 100 --seed 0 \
		--policy $(MODELS)/dqn_paper.zip $(MODELS)/dqn_safe_gap.zip idm idle random \
		--json $(MODELS)/evaluation.json --markdown $(MODELS)/evaluation.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
