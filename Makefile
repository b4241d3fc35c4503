# fovea's entry points. One build profile (dev, dependencies optimised) serves tests, benchmarks
# and the pipeline; the target directory lives outside the clone so clones share one build.
export CARGO_TARGET_DIR ?= $(HOME)/.cache/fovea/target
CARGO ?= cargo
FOVEA = $(CARGO_TARGET_DIR)/debug/fovea

.PHONY: pipeline test bench bench-net bench-env results sb3 fmt lint build

build:
	$(CARGO) build --bin fovea

pipeline: build
	$(FOVEA) validate pipelines/quick.yaml
	$(FOVEA) run pipelines/quick.yaml
	$(FOVEA) inspect datasets/quick/render
	@echo "report: reports/quick/report.html (and report.md, metrics.json, figures/)"

# The suite's own dependencies (a Python venv with the readers, Chromium) are installed by
# scripts/test-deps, the one place that knows them; .ci/run calls this target.
FOVEA_VENV ?= $(HOME)/.cache/fovea/venv-test
export FOVEA_VENV
test:
	scripts/test-deps >/dev/null
	FOVEA_PYTHON="$(FOVEA_VENV)/bin/python" $(CARGO) test

bench: build bench-net
	$(FOVEA) bench frames --resolution 128 --threads 1,2

# The Q-network's training step, batch forward and batch-1 inference for the paper's network at
# 128 px and quick.yaml's at 64 px, in fp32 and bf16, each beside the same case in PyTorch
# (fp32, and bf16 under CPU autocast) when a Python with torch is at $(TORCH_PYTHON)
# (python3 -m venv .venv-bench && .venv-bench/bin/pip install torch; PyPI's build is the CUDA
# one, several GB). Interleaved, $(BENCH_ROUNDS) rounds, so both see the same load: compare
# medians over the rounds. fovea's bf16 needs AMX; elsewhere those lines say why they are missing.
TORCH_PYTHON ?= .venv-bench/bin/python
BENCH_ROUNDS ?= 3
NET_PAPER = --resolution 128 --channels 32,64,128 --dense 256,128 --batch 64 --threads 2
NET_QUICK = --resolution 64 --channels 16,32,64 --dense 128,64 --batch 64 --threads 2
bench-net: build
	@for round in $$(seq $(BENCH_ROUNDS)); do \
	  for net in "$(NET_PAPER)" "$(NET_QUICK)"; do \
	    for p in fp32 bf16; do \
	      $(FOVEA) bench net --quiet $$net --precision $$p || true; \
	      if [ -x "$(TORCH_PYTHON)" ]; then $(TORCH_PYTHON) bench/torch_net.py $$net --dtype $$p; \
	      else echo "(no PyTorch at $(TORCH_PYTHON): fovea's figures only)"; fi; \
	    done; \
	  done; \
	done

# The published results: each pipeline of $(RESULTS) run to the end and published by
# `fovea publish` into docs/results/<pipeline>/ (metrics.json, predictions.parquet, report.md,
# figures, run.json), and the one table over them all rewritten in docs/results.md. On 2 cores
# quick takes minutes, paper about 1.5-2 h with bf16 on AMX, paper-plus about 1.5 h in fp32
# (see their headers); a run resumes from its last checkpoint if interrupted.
# `make results RESULTS=paper-plus` redoes one.
RESULTS ?= quick paper paper-plus
results: build
	@for p in $(RESULTS); do \
	  $(FOVEA) run pipelines/$$p.yaml && $(FOVEA) publish pipelines/$$p.yaml --dest docs/results || exit 1; \
	done

# Stable-Baselines3's DQN("CnnPolicy") trained on quick.yaml's scene for its DQN stage's step
# budget, scored by fovea.evaluate, printed beside fovea's DQN when `make pipeline` has run. Its
# own venv (PyPI's torch is the CUDA build, several GB; it runs on the CPU). Measured
# 2026-12-18 on 2 cores: 9,600 steps trained in 127 s after a 5.6 GB venv install. SB3_ARGS passes
# options to python/examples/sb3_dqn.py (e.g. SB3_ARGS="--steps 2000").
SB3_VENV ?= $(HOME)/.cache/fovea/venv-sb3
SB3_ARGS ?=
sb3:
	@test -x "$(SB3_VENV)/bin/python" || python3 -m venv "$(SB3_VENV)"
	"$(SB3_VENV)/bin/python" -m pip install -q --disable-pip-version-check torch stable-baselines3 gymnasium maturin pyarrow
	VIRTUAL_ENV="$(SB3_VENV)" "$(SB3_VENV)/bin/python" -m maturin develop --quiet --manifest-path python/Cargo.toml
	"$(SB3_VENV)/bin/python" python/examples/sb3_dqn.py pipelines/quick.yaml $(SB3_ARGS)

# Environment steps per second through the Python package (1 environment and 8 vectorised)
# against the Rust environment alone, at 64 and 128 px (the test venv has the package).
bench-env:
	scripts/test-deps >/dev/null
	"$(FOVEA_VENV)/bin/python" python/examples/bench_env.py pipelines/quick.yaml

fmt:
	$(CARGO) fmt

lint:
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings
