# fovea's entry points. One build profile (dev, dependencies optimised) serves tests, benchmarks
# and the pipeline; the target directory lives outside the clone so clones share one build.
export CARGO_TARGET_DIR ?= $(HOME)/.cache/fovea/target
CARGO ?= cargo
FOVEA = $(CARGO_TARGET_DIR)/debug/fovea

.PHONY: pipeline test bench fmt lint build

build:
	$(CARGO) build --bin fovea

pipeline: build
	$(FOVEA) validate pipelines/quick.yaml
	$(FOVEA) run pipelines/quick.yaml
	$(FOVEA) inspect datasets/quick/render

test:
	$(CARGO) test

bench: build
	$(FOVEA) bench frames --resolution 128 --threads 1,2

fmt:
	$(CARGO) fmt

lint:
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings
