"""``python -m mtlfw.predict``: per-frame predictions and pictures (the app lives in :mod:`mtlfw.apps.predict`)."""

from mtlfw.apps.predict import main, predict

__all__ = ["main", "predict"]

if __name__ == "__main__":
    main()
