# The README's commands, as make targets.
.PHONY: install install-launchers verify test test-all lint bench paper sweep-speed policies

install:
	pip install "torch==2.13.0" || pip install torch --index-url https://download.pytorch.org/whl/cpu
	pip install -e ".[dev]"

# the Hydra launchers' extras (joblib, Ray, submitit for SLURM)
install-launchers:
	pip install -e ".[dev,joblib,ray,slurm]"

# the main job: verify the shipped CartPole controller
verify:
	python verify/verify.py env=cartpole

test:
	python -m pytest

test-all:
	python -m pytest -m "slow or not slow"

lint:
	ruff check .

# the focused micro-benchmarks (results/*.md)
bench:
	python verify/bench_render.py
	python verify/bench_bounds.py
	python verify/bench_observation.py
	python verify/bench_policy.py
	python verify/bench_reach.py

# the paper's experiments as multiruns of the benchmark app (results/paper/; see results/README.md)
LAUNCHER ?= joblib
paper:
	for e in runtime observation_sets reach_sets slackness image_sizes; do \
	  python verify/benchmark.py -m experiment=$$e hydra/launcher=$(LAUNCHER) || exit 1; \
	done

# the three-env, three-size sweep timed under each launcher (results/sweep_speed.md)
sweep-speed:
	python verify/benchmark.py 'sweep_speed=[serial,serial:1,joblib,ray]' 'sweep_args=["verify=split","horizon=6"]'
	python verify/benchmark.py 'sweep_speed=[serial,serial:1,joblib,ray]' out=results/sweep_quick

# retrain the shipped controllers (hours on 2 CPU cores; see results/policies/*.json)
policies:
	for env in cartpole pendulum acrobot; do for size in 25 50 100; do \
	  python train/train.py env=$$env image_size=$$size train.out=results/policies/$${env}_$${size}px.zip; \
	done; done
