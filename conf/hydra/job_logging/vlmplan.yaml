# Short console lines that a progress bar can share; the full log goes to the job's folder.
version: 1
formatters:
  simple:
    format: "[%(asctime)s %(levelname)s %(name)s] %(message)s"
    datefmt: "%H:%M:%S"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
loggers:
  LiteLLM: {level: WARNING}
  httpx: {level: WARNING}
  alembic: {level: WARNING}
  mlflow: {level: WARNING}
  OpenGL: {level: WARNING}
disable_existing_loggers: false
