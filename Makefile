# coinbench — the commands a user runs. `make setup` once on a new machine, then
# `make eval TASK=...`. Everything else (tests, tables, nightly, bench) builds on it.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
BIN    := target/release/coinbench
# EGL for off-screen MuJoCo rendering; fontconfig and a font for the plots.
EGL_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libfontconfig1-dev fonts-dejavu-core pkg-config

TASK     ?= metaworld-drawer-open
MODEL    ?=
STRATEGY ?=
PRESET   ?= smoke
SEEDS    ?=
WEIGHTS  ?=
# analyze: model ids or checkpoint directories (results/checkpoints/…), compared side by side
MODELS   ?= vit-ti16 vit-ti16+coin

SPEC     ?=
LAUNCHER ?= local
# A single-node Slurm cluster on this machine, for the sweep tests.
CLUSTER  := crates/sweep/slurm/cluster.sh

.PHONY: setup egl venv build doctor gpu-check eval experts test lint tables nightly bench analyze sweep slurm-up slurm-down clean-venv

## setup: Debian EGL packages, the venv with pinned simulators, torch and python/ (editable), a release build (idempotent)
setup: egl venv .cargo/config.toml build

egl:
	@if dpkg -s $(EGL_PACKAGES) >/dev/null 2>&1; then echo "EGL packages present"; else \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $(EGL_PACKAGES); fi

venv: $(VENV)/.installed

# The pinned requirements, then python/ as the `coinbench` package (checkpoint loader,
# encoders, envs), editable: the venv runs the checkout's code.
$(VENV)/.installed: python/requirements.txt python/requirements-test.txt python/constraints.txt python/pyproject.toml
	@[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c python/constraints.txt -r python/requirements.txt -r python/requirements-test.txt
	$(PY) -m pip install -q --no-deps -e python/
	@touch $@

.cargo/config.toml: $(VENV)/.installed python/tools/cargo_config.py
	$(PY) python/tools/cargo_config.py

build: .cargo/config.toml
	cargo build --release -p coinbench

## doctor: run first on a new machine: versions, CUDA, the renderer, threads, one env per domain, disk
doctor: build
	$(BIN) doctor

## gpu-check: the checks that need a GPU (under 10 minutes on one) -> results/bench/gpu.json: the CUDA parity tests (failing, not
## skipping, without a GPU), then `bench gpu`: encoder parity, a tiny finetune twice (same bytes) and a PEFT run,
## `bench model` against PyTorch, evaluation scaling, and one paper-preset ViT-B/16 step at batch 256 on the chunked path
gpu-check: build
	COINBENCH_REQUIRE_CUDA=1 cargo test --release -p coinbench-models --test models cuda_parity:: -- --nocapture
	$(BIN) bench gpu

## eval: demos if missing, then train and evaluate each seed; prints each seed's best score and mean ± std
eval: build
	$(BIN) eval $(TASK) --preset $(PRESET) \
	  $(if $(MODEL),--model $(MODEL)) $(if $(STRATEGY),--strategy $(STRATEGY)) \
	  $(if $(SEEDS),--seeds $(SEEDS)) $(if $(WEIGHTS),--weights $(WEIGHTS)) $(if $(VIDEO),--video)

## experts: train TASK's SAC expert from its spec's seed (envs/experts/), then score it (results/experts.json)
experts: build
	$(BIN) experts train $(TASK)
	$(BIN) experts eval $(TASK) --episodes 20

## test: the whole suite, on the real simulators, libtorch and Slurm. The sweep tests
## submit to a real cluster: where none answers, a single-node one is started for the
## tests and stopped after (root; see crates/sweep/slurm/cluster.sh).
## Each binary's build and run time is printed at the end (python/tools/test_times.py).
TEST_CMD := $(PY) python/tools/test_times.py -- cargo test --release --workspace --timings --no-fail-fast
test: .cargo/config.toml
	@if sinfo -h >/dev/null 2>&1; then $(TEST_CMD); else \
	  echo "make test: no Slurm cluster answers; starting a single-node one for the sweep tests ($(CLUSTER))"; \
	  $(CLUSTER) install && $(CLUSTER) up || exit 1; \
	  status=0; $(TEST_CMD) || status=$$?; $(CLUSTER) down; exit $$status; fi

## lint: the checks CI runs before the tests (one style, no clippy warnings)
lint: .cargo/config.toml
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -- -D warnings

## sweep: a grid of runs, e.g. make sweep SPEC=envs/sweeps/main.json LAUNCHER=slurm
sweep: build
	@[ -n "$(SPEC)" ] || { echo "make sweep: name a sweep file, e.g. SPEC=envs/sweeps/main.json (LAUNCHER=local|slurm)"; exit 2; }
	$(BIN) sweep $(SPEC) --launcher $(LAUNCHER)

slurm-up:
	$(CLUSTER) install
	$(CLUSTER) up

slurm-down:
	$(CLUSTER) down

tables: build
	$(BIN) tables

nightly: build
	$(BIN) regress --baseline results/baselines/nightly.json --report results/nightly --junit results/nightly/junit.xml

## bench: each prints ratios against a baseline measured in the same run (results/bench/*.json)
bench: build
	$(BIN) bench sim
	$(BIN) bench perf
	$(BIN) bench model

## analyze: Fourier amplitude, equivariance and attention rollout on TASK's demo frames, and the compute table (results/analysis/)
analyze: build
	@for a in fourier equivariance rollout; do \
	  $(BIN) analyze $$a $(MODELS) --tasks $(TASK) --preset $(PRESET) $(if $(WEIGHTS),--weights $(WEIGHTS)) || exit 1; done
	$(BIN) analyze compute $(MODELS) $(if $(WEIGHTS),--weights $(WEIGHTS))

clean-venv:
	rm -rf $(VENV) .cargo/config.toml
