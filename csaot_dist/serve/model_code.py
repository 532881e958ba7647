"""The code of a logged tracker model (MLflow's "models from code"): MLflow runs this file at load time
and takes the model it sets. It imports the installed package's ``TrackerModel``, so the loaded model is
that class (and raises that package's ``TrackerError``), not a copy of it."""

from mlflow.models import set_model

from csaot_dist.serve.tracker_model import TrackerModel

set_model(TrackerModel())
