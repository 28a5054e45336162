"""The code of every lit_safety MLflow model (models-from-code): MLflow runs this file on load."""

from mlflow.models import set_model

from lit_safety.filter.pyfunc import FilterModel

set_model(FilterModel())
