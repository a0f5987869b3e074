"""Test-wide settings: keep mlflow from phoning home while the suite runs."""

import os

os.environ["MLFLOW_DISABLE_TELEMETRY"] = "true"
