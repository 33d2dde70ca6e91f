# The README's commands, as make targets.
.PHONY: install verify test test-all lint bench policies

install:
	pip install "torch==2.13.0" || pip install torch --index-url https://download.pytorch.org/whl/cpu
	pip install -e ".[dev]"

# the main job: verify the shipped CartPole controller
verify:
	python verify/verify.py env=cartpole

test:
	python -m pytest

test-all:
	python -m pytest -m "slow or not slow"

lint:
	ruff check .

bench:
	python verify/bench_render.py
	python verify/bench_bounds.py
	python verify/bench_observation.py
	python verify/bench_policy.py
	python verify/bench_reach.py

# retrain the shipped controllers (hours on 2 CPU cores; see results/policies/*.json)
policies:
	for env in cartpole pendulum acrobot; do for size in 25 50 100; do \
	  python train/train.py env=$$env image_size=$$size train.out=results/policies/$${env}_$${size}px.zip; \
	done; done
