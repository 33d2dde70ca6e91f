# SLURM's code path run on this machine (hydra-submitit-launcher): pip install -e ".[slurm]"
#   python verify/verify.py -m env=pendulum,cartpole hydra/launcher=submitit_local
# Every job is a separate process started at once (no limit on how many run together), with
# its logs and pickles in <sweep dir>/.submitit/. Use it to try a sweep before sending it to a
# cluster with submitit_slurm, not for speed (joblib is the local parallel launcher). Torch
# threads per job: `cpus_per_task` (the apps' `threads`, auto, follows it). Fields:
# hydra_plugins.hydra_submitit_launcher.config.LocalQueueConf.
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60
cpus_per_task: 1
gpus_per_node: null
tasks_per_node: 1
mem_gb: null
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
