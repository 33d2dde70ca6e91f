# The README's commands, as make targets.
.PHONY: install verify test test-all lint bench

install:
	pip install "torch==2.13.0" || pip install "torch>=2.1" --index-url https://download.pytorch.org/whl/cpu
	pip install -e ".[dev]"

test:
	python -m pytest

test-all:
	python -m pytest -m "slow or not slow"

lint:
	ruff check .

bench:
	python verify/bench_render.py
