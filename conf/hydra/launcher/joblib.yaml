# Parallel jobs in local processes (hydra-joblib-launcher): pip install -e ".[joblib]"
#   python verify/benchmark.py -m experiment=sweep hydra/launcher=joblib
#   python verify/verify.py -m env=pendulum,cartpole,acrobot hydra/launcher=joblib hydra.launcher.n_jobs=3
# `n_jobs` jobs run at once, each in its own worker process (loky). Torch threads per job: the
# apps' `threads` (default auto: $OMP_NUM_THREADS, which loky sets in its workers to
# cores // n_jobs, 1 here on 2 cores, unless the shell sets it); the app applies it with
# torch.set_num_threads, also in a worker that imported torch for an earlier job. Keep
# n_jobs x threads <= cores: the verifier's small matrix products slow down, not up, when
# threads outnumber the cores. Fields: hydra_plugins.hydra_joblib_launcher.config.
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2
backend: null
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
