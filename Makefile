# lit_safety: every target documents itself with a `## comment`; `make help` lists them.
TORCH_VERSION ?= 2.13.0
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.DEFAULT_GOAL := help
.PHONY: help setup demo test test-all lint format bench docs docs-serve ui serve clean train members sweep ensembles

help: ## List the targets
	@grep -hE '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN{FS=":.*## "}{printf "  \033[36m%-10s\033[0m %s\n", $$1, $$2}'

# a moved or copied checkout: the venv's scripts name the old folder's python, so the venv is
# made again here; the tracking store is pointed at this folder by `lit-safety members relocate`
MADE_IN := $(shell cat $(VENV)/.location 2>/dev/null)
ifneq ($(MADE_IN),)
ifneq ($(MADE_IN),$(CURDIR))
$(warning this checkout was set up in $(MADE_IN): making .venv again here; then run `$(BIN)/lit-safety members relocate` if mlruns/ came along)
$(shell rm -rf $(VENV))
endif
endif

# torch comes first, by pip, from the wheel on disk (pip's constraints keep a multi-GB CUDA build
# out). The rest goes in by uv, held to that torch and compiled to bytecode as pip does (else each
# fresh clone's first tests compile it: make test took 3.5 min, not 2.7); pip if uv fails.
$(STAMP): pyproject.toml lit_safety/filter/_qp2d.c
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip uv
	$(BIN)/pip install --quiet torch==$(TORCH_VERSION)
	echo "torch==$(TORCH_VERSION)" > $(VENV)/torch-pin.txt
	$(BIN)/uv pip install --quiet --native-tls --compile-bytecode --python $(BIN)/python \
		--constraint $(VENV)/torch-pin.txt \
		-e '.[dev]' || $(BIN)/pip install --quiet -e '.[dev]'
	echo "$(CURDIR)" > $(VENV)/.location
	touch $(STAMP)

setup: $(STAMP) ## Make .venv: pinned torch first (TORCH_VERSION=2.13.0 by default), then the project

DEMO_DATA ?= data/highway-demo
DEMO_OOD ?= two-way exit
CLI := $(BIN)/lit-safety

demo: setup ## The paper's whole study on highway-env: collect, embed, sweep, ensembles, closed loop, report
	$(CLI) demo

TEST_WORKERS ?= 2

test: setup ## Run the test suite (offline, CPU; slow tests excluded; TEST_WORKERS=2 processes)
	HF_HUB_OFFLINE=1 $(BIN)/pytest -n $(TEST_WORKERS) --dist loadgroup

test-all: setup ## Run every test, slow ones included
	HF_HUB_OFFLINE=1 $(BIN)/pytest -n $(TEST_WORKERS) --dist loadgroup -m ''

docs: setup ## The docs site, --strict (a broken link or reference fails), into docs/_site
	cd docs && NO_MKDOCS_2_WARNING=1 ../$(BIN)/mkdocs build --strict --quiet

docs-serve: setup ## Serve the docs on 127.0.0.1:8000, rebuilt as they change
	cd docs && NO_MKDOCS_2_WARNING=1 ../$(BIN)/mkdocs serve --dev-addr 127.0.0.1:8000

lint: setup ## ruff: lint and format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup ## ruff: fix what can be fixed and format
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: setup ## Benchmarks, figures printed: backbones, DataModule, member epochs, sweep grid, ensembles, filter, QP, simulator, toy demo
	@$(BIN)/python -c "import cvxpy" 2>/dev/null || $(BIN)/pip install --quiet cvxpy \
		|| echo "cvxpy did not install: the filter benchmark runs without its baseline"
	HF_HUB_OFFLINE=1 $(BIN)/python -m tests.bench.run $(SUITES)

ui: setup ## MLflow UI on 127.0.0.1:5000 over MLFLOW_TRACKING_URI, else mlruns/ (one worker, low memory)
	MLFLOW_DISABLE_TELEMETRY=true MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false $(BIN)/mlflow ui --host 127.0.0.1 --port 5000 --workers 1 \
		--backend-store-uri "$${MLFLOW_TRACKING_URI:-sqlite:///mlruns/mlflow.db}" --default-artifact-root mlruns/artifacts

MODEL ?= models:/ensemble-demo@weighted-sablas_idbf-ae-conv
PORT ?= 5001

serve: setup ## Serve a registered member or ensemble on 127.0.0.1 (PORT=5001): make serve MODEL=models:/NAME@ALIAS
	PATH="$(CURDIR)/$(BIN):$$PATH" MLFLOW_DISABLE_TELEMETRY=true MLFLOW_TRACKING_URI="$${MLFLOW_TRACKING_URI:-sqlite:///$(CURDIR)/mlruns/mlflow.db}" \
		$(BIN)/mlflow models serve -m "$(MODEL)" --env-manager local --host 127.0.0.1 --port $(PORT) --workers 1

clean: ## Remove the venv, caches and demo data (mlruns/ is kept)
	rm -rf $(VENV) data .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

METHOD ?= idbf
BACKBONE ?= ae-conv
SEED ?= 42
EPOCHS ?= 40

# the demo's held-out towns only on the demo's data; elsewhere OOD=... names the dataset's own
OOD ?= $(if $(filter data/highway-demo,$(DEMO_DATA)),$(DEMO_OOD),)

train: setup ## Train and register one member: make train METHOD=idbf|sablas|dh BACKBONE=ae-conv SEED=42 [DEMO_DATA=DIR OOD='Town05 Town06']
	$(CLI) train --method $(METHOD) --backbone $(BACKBONE) --seed $(SEED) --data $(DEMO_DATA) \
		--max-epochs $(EPOCHS) $(if $(strip $(OOD)),--ood-towns $(OOD),)

members: setup ## List the registered members
	$(CLI) members list

SWEEP ?= sweeps/demo.yaml

sweep: setup ## Run or resume an Optuna sweep: make sweep SWEEP=sweeps/demo.yaml (pools land in the registry)
	$(CLI) sweep run $(SWEEP)
	$(CLI) sweep status $(SWEEP)

ENSEMBLES ?= sweeps/ensembles-demo.yaml

ensembles: setup ## Build and score every ensemble of a spec from the registry: make ensembles ENSEMBLES=...
	$(CLI) ensembles --spec $(ENSEMBLES)
