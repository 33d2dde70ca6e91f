"""The benchmark app: one job per (env, image size, policy, verifier setting) (Hydra app).

    python verify/benchmark.py env=acrobot image_size=50 bench.kind=reach verify=split
    python verify/benchmark.py -m experiment=runtime [hydra/launcher=joblib]
    python verify/benchmark.py collect=SWEEP_DIR [out=DIR]
    python verify/benchmark.py sweep_speed=[serial,joblib,ray]

A job (`bench.kind`) is either `observation` (the observation bound of the env's initial box,
timed, with its tightness and the observation-set figure) or `reach` (the verify app's whole
verification: reach.json, reach.png, samples.npz, verify's summary in benchmark.log). Each job
writes its record, job.json. At the end of a multirun the sweep's records are joined into the
experiment's tables and figures (conf/experiment/<name>.yaml; written to `out`, by default
the sweep directory) and a summary.md over the jobs; `collect=DIR` does the same for a
finished sweep. `sweep_speed=` times the three-env, three-size `sweep` experiment under each
listed launcher, one after another, and writes sweep_speed.md. See results/README.md for the
command behind every table and figure.
"""

import hydra
from omegaconf import DictConfig

from certgym.apps import check_launcher, run_app


def job(cfg: DictConfig, run_dir):
    # MODES: join a finished sweep, time launchers, or run one job
    if cfg.collect:
        from certgym.benchmark import collect, read_collect_dir
        from certgym.sweep import exit_if_failed, read_records, summarised_dirs, write_summary

        sweep = read_collect_dir(cfg.collect)
        records = read_records(sweep)
        own = summarised_dirs(sweep)
        if own is not None:  # the jobs the multirun counted (a reused dir keeps older ones)
            records = [r for r in records if r["dir"] in own]
        for path in [*write_summary(sweep, records), *collect(sweep, cfg.out or sweep, records)]:
            print(f"wrote {path}")
        exit_if_failed(records)
        return None
    if cfg.sweep_speed:
        from certgym.sweep import sweep_speed

        return sweep_speed(cfg)
    from certgym.benchmark import run_job

    return run_job(cfg, run_dir)


@hydra.main(config_path="../conf", config_name="benchmark_app", version_base=None)
def main(cfg: DictConfig) -> None:
    run_app(job, cfg, "benchmark")


if __name__ == "__main__":
    check_launcher()  # (a missing launcher plugin: one line, not Hydra's traceback)
    main()
