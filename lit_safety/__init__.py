"""Ensembles of vision-based safety control filters."""

import os

# MLflow 3 starts a telemetry client when it is imported: it fetches a config from the internet
# and sends usage records. Nothing here reaches the network unasked, so it is off unless the
# user sets MLFLOW_DISABLE_TELEMETRY=false (it must be set before mlflow is first imported).
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

__version__ = "0.1.0"
