"""Using a trained network outside training: :class:`Predictor` (checkpoint in, scans in, typed
results out) and the scan readers the predict command uses."""

from mtlfw.inference.predictor import Detections, Prediction, Predictor

__all__ = ["Detections", "Prediction", "Predictor"]
