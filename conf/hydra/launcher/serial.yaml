# Hydra's built-in basic launcher, named explicitly: multirun jobs run one after another in
# this process (Hydra's default too), so benchmark sweeps time one job at a time and need no
# extra. Torch uses its default threads (all cores) unless `threads=` says otherwise.
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
