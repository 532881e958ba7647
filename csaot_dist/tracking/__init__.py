from csaot_dist.tracking.mlflow_tracker import DEFAULT_URI, Tracker, TrackingError, load_run_config, resolve_uri

__all__ = ["DEFAULT_URI", "Tracker", "TrackingError", "load_run_config", "resolve_uri"]
