# The two commands of the README: `make demo` and `make test`.
SHELL := /bin/bash
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
VENV := $(ROOT)/.venv
export LIBTORCH_USE_PYTORCH := 1
export PATH := $(VENV)/bin:$(PATH)

.PHONY: setup demo test test-rust test-python lint test-cluster bench bench-learning study

setup:
	@scripts/setup.sh

demo: setup
	@scripts/demo.sh

test: setup lint test-rust test-python

lint:
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --quiet -- -D warnings

test-rust:
	cargo test --workspace

test-python:
	cd py-env-server && $(VENV)/bin/python -m pytest -q tests

# The Slurm recipe on a one-node Slurm of this machine (installs slurm-wlm and munge; root).
test-cluster: setup
	@scripts/test_cluster.sh

bench: setup
	@scripts/bench.sh

# Long (hours) and resumable: plain MBPO against the published learning curves.
bench-learning: setup
	@scripts/bench_learning.sh

# Hours, resumable: does the trained controller beat MBPO's schedule on the study problem?
study: setup
	@scripts/study.sh
