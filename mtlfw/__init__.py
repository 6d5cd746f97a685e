"""mtlfw: plugin-based multi-task LiDAR perception."""

__version__ = "0.1.0"

__all__ = ["Detections", "Prediction", "Predictor", "__version__"]


def __getattr__(name: str):
    # ``from mtlfw import Predictor`` without importing torch for ``import mtlfw``
    if name in ("Predictor", "Prediction", "Detections"):
        from mtlfw import inference

        return getattr(inference, name)
    raise AttributeError(f"module 'mtlfw' has no attribute {name!r}")
