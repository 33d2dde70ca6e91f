# Jobs on a SLURM cluster (hydra-submitit-launcher): pip install -e ".[slurm]"
#   python verify/benchmark.py -m experiment=sweep hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=PARTITION [hydra.launcher.timeout_min=120]
# Run from a login node with this checkout on a shared file system; the launching process
# waits for the jobs, then writes the sweep's summary and tables. Each job is one task with
# `cpus_per_task` CPUs (the apps' `threads`, auto, follows it); `setup` lines run in the batch
# script before the job (e.g. activating the virtual environment). Fields:
# hydra_plugins.hydra_submitit_launcher.config.SlurmQueueConf.
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 60
cpus_per_task: 2
gpus_per_node: null
tasks_per_node: 1
mem_gb: 8
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
partition: null
qos: null
comment: null
constraint: null
exclude: null
gres: null
cpus_per_gpu: null
gpus_per_task: null
mem_per_gpu: null
mem_per_cpu: null
account: null
signal_delay_s: 120
max_num_timeout: 0
additional_parameters: {}
array_parallelism: 256
setup: null
