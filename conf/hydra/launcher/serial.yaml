# Hydra's built-in basic launcher, named explicitly: multirun jobs run one after another in
# this process (Hydra's default too), so benchmark sweeps time one job at a time.
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
