# Run multirun jobs one after another in this process (Hydra's built-in basic launcher), so
# benchmark sweeps measure one job at a time on a quiet machine.
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
