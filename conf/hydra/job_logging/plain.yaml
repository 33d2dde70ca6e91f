# Job logging for certgym's apps: messages as they are (no time or logger prefix), on the
# console and in the job's <app>.log (verify.log, train.log, benchmark.log) in its run
# directory, so the log holds exactly the summary a person reads on screen.
version: 1
formatters:
  plain:
    format: "%(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: plain
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: plain
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
