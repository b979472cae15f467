# shapdrive: `make demo` and `make test` do all set-up on a fresh machine; `make test-fast`
# runs the fast tier of the tests (not marked slow) in a few minutes.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
MODELS := data/models

.PHONY: install test test-fast lint typecheck docs-site demo bench fuzz models evaluation quickstart quickstart-ppo sample docs clean

# cut-in-v0's training settings beyond Table I (see docs/scenarios.md, "cut-in-v0")
CUT_IN_TRAIN := --gamma 0.8

install: $(STAMP)

# The CPU build of torch 2.13.0 lies on this machine's disk: install it first, so that
# the project's torch range is already satisfied and pip fetches no CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	command -v chromium >/dev/null || apt-get install -y --no-install-recommends chromium || \
		(apt-get update && apt-get install -y --no-install-recommends chromium)
	touch $(STAMP)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# mypy with [tool.mypy] in pyproject.toml: strict on infra/, analyzer/pipeline/, the
# manifest's models and service/; the rest of the library checked as well.
typecheck: install
	$(BIN)/mypy

# The manual (mkdocs.yml, docs/) into site/: --strict fails on a broken link, a missing
# page or a docstring it cannot render (not with --quiet: that hides the warnings from
# --strict too). Its commands are run by tests/test_docs.py.
docs-site: install
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# Every test (CI, and before a stop): about 20 min on 2 cores.
test: lint typecheck docs-site
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

# The fast tier, after every change: the tests not marked slow, on tiny recordings and
# analyses made in the run (tests/synthetic.py); `make test` runs the slow ones too.
test-fast: install
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not slow"

# The hostile-file fuzz tests (tests/security/test_fuzz.py) with fresh randomness and 25x
# the examples `make test` runs: about 20 min on 2 cores. FUZZ_EXAMPLES=N for more.
FUZZ_EXAMPLES ?= 50000
fuzz: install
	SHAPDRIVE_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) SHAPDRIVE_FUZZ_RANDOM=1 \
		$(BIN)/python -m pytest -q -n 2 tests/security/test_fuzz.py

DEMO := out/demo
PORT ?= 8000

# `make demo PORT=8080` when 8000 is taken (checked before the pipeline runs)
demo: install
	$(BIN)/shapdrive demo --out $(DEMO) --port $(PORT)

# The shipped sample drive file (tests and the demo use it).
sample: install
	$(BIN)/shapdrive record --model $(MODELS)/dqn_paper.zip --drives 40 --seed 0 \
		--out data/drives --name sample --overwrite

# Every bench/*.py, through bench/report.py, which writes BENCHMARKS.md. wrk drives the
# service load test; without it (apt failing) service_load.py uses its Python generator.
# 30 min a script at most: scale.py's four analyses took 15 min on a slow day of this VM.
bench: install
	command -v wrk >/dev/null || apt-get install -y wrk || \
		echo "bench: wrk not installed; service_load.py falls back to a Python load generator"
	$(BIN)/python bench/report.py --timeout 1800

# Re-create the shipped models and their evaluation tables (about 4 min a car-following
# model, 10 min the cut-in model).
models: install
	$(BIN)/shapdrive train --reward paper --seed 0 --out $(MODELS)/dqn_paper.zip
	$(BIN)/shapdrive train --reward safe-gap --seed 0 --out $(MODELS)/dqn_safe_gap.zip
	$(BIN)/shapdrive train --env cut-in-v0 $(CUT_IN_TRAIN) --seed 0 --out $(MODELS)/dqn_cut_in.zip
	$(MAKE) evaluation

# A DQN that shapdrive did not train: highway-env's quickstart recipe on highway-fast-v0,
# plain stable-baselines3 (about 10 min). The benches and "Your own model" use it.
quickstart: install
	$(BIN)/python bench/quickstart_model.py --out $(MODELS)/dqn_highway_fast.zip

# A PPO on highway-fast-v0, highway-env's published recipe (2e4 steps) through `shapdrive
# train --algo ppo`; `make docs` trains it first where it is missing.
PPO_QUICKSTART := $(MODELS)/ppo_highway_fast.zip
quickstart-ppo: install
	$(BIN)/shapdrive train --algo ppo --env highway-fast-v0 --timesteps 20000 --seed 0 \
		--out $(PPO_QUICKSTART)

$(PPO_QUICKSTART): | $(STAMP)
	$(MAKE) quickstart-ppo

# The evaluation tables alone, on the shipped models (about 6 min).
evaluation: install
	$(BIN)/shapdrive evaluate --episodes 100 --seed 0 \
		--policy $(MODELS)/dqn_paper.zip $(MODELS)/dqn_safe_gap.zip idm idle random \
		--json $(MODELS)/evaluation.json --markdown $(MODELS)/evaluation.md
	$(BIN)/shapdrive evaluate --env cut-in-v0 --episodes 100 --seed 0 \
		--policy $(MODELS)/dqn_cut_in.zip idm idle random \
		--json $(MODELS)/evaluation_cut_in.json --markdown $(MODELS)/evaluation_cut_in.md
	$(BIN)/shapdrive evaluate --env cut-in-v0 --episodes 100 --seed 1 \
		--policy $(MODELS)/dqn_cut_in.zip idm \
		--json $(MODELS)/evaluation_cut_in_seed1.json --markdown $(MODELS)/evaluation_cut_in_seed1.md
	$(BIN)/shapdrive evaluate --env highway-fast-v0 --episodes 100 --seed 0 \
		--policy $(MODELS)/dqn_highway_fast.zip $(wildcard $(PPO_QUICKSTART)) idm \
		--json $(MODELS)/evaluation_highway_fast.json --markdown $(MODELS)/evaluation_highway_fast.md

# The shipped analyses of both models, their comparison, and the figures under docs/.
DOCS := out/docs
docs: install $(PPO_QUICKSTART)
	$(BIN)/shapdrive record --model $(MODELS)/dqn_safe_gap.zip --drives 40 --seed 0 \
		--out $(DOCS)/drives_safe_gap --name safe_gap --overwrite
	$(BIN)/shapdrive analyze data/drives/sample.mcap --out $(DOCS)/paper --seed 0 --overwrite
	$(BIN)/shapdrive analyze $(DOCS)/drives_safe_gap --out $(DOCS)/safe_gap --seed 0 --overwrite
	$(BIN)/shapdrive compare $(DOCS)/paper $(DOCS)/safe_gap --out $(DOCS)/compare
	$(BIN)/shapdrive record --model $(MODELS)/dqn_cut_in.zip --drives 40 --seed 0 --workers 2 \
		--out $(DOCS)/drives_cut_in --name cut_in --overwrite
	$(BIN)/shapdrive analyze $(DOCS)/drives_cut_in --out $(DOCS)/cut_in --seed 0 --overwrite
	$(BIN)/shapdrive record --model $(MODELS)/dqn_highway_fast.zip --env highway-fast-v0 \
		--drives 40 --seed 0 --workers 2 --out $(DOCS)/drives_quickstart --name quickstart --overwrite
	$(BIN)/shapdrive analyze $(DOCS)/drives_quickstart --out $(DOCS)/quickstart --seed 0 --overwrite
	$(BIN)/shapdrive record --model $(PPO_QUICKSTART) --drives 40 --seed 0 --workers 2 \
		--out $(DOCS)/drives_ppo --name ppo --overwrite
	$(BIN)/shapdrive analyze $(DOCS)/drives_ppo --out $(DOCS)/ppo --seed 0 --overwrite
	$(BIN)/shapdrive compare $(DOCS)/quickstart $(DOCS)/ppo --out $(DOCS)/compare_ppo
	$(BIN)/python -m analyzer.docs $(DOCS) docs
	$(BIN)/python docs/screenshot.py $(DOCS)/paper docs/page.png

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache site
