# Jobs as Ray tasks (hydra-ray-launcher): pip install -e ".[ray]"
#   python verify/benchmark.py -m experiment=sweep hydra/launcher=ray
#       (starts a local Ray cluster for the sweep; it stops when the sweep's process ends)
#   python verify/benchmark.py -m experiment=sweep hydra/launcher=ray \
#       hydra.launcher.ray.init.address=HEAD_IP:6379
#       (an existing cluster, started there with `ray start --head`; every node needs this
#       checkout installed at the same path, since jobs read the shipped policies from it)
# Each job is one task with `remote.num_cpus` CPUs; Ray sets OMP_NUM_THREADS to that in its
# workers, and the apps' `threads` (auto) follows it. Fields:
# hydra_plugins.hydra_ray_launcher._config.RayConf (init: ray.init's arguments; remote:
# ray.remote's).
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:
    address: null
    # Present (null: Ray's default) so that the launcher's own 75 MB default, which Ray refuses
    # when connecting to an existing cluster, is not applied.
    object_store_memory: null
    include_dashboard: false
  remote:
    num_cpus: 1
