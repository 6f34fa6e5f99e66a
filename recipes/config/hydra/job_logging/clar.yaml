# Hydra job logging of recipes/pretrain.py: the console only. The recipe attaches a file handler
# (same format) writing <run_dir>/pretrain.log once the run is accepted, so a refused run leaves no
# file behind.
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
root:
  level: INFO
  handlers: [console]

disable_existing_loggers: false
