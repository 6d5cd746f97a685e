"""``python -m mtlfw.export``: a checkpoint's network as ONNX (the app lives in :mod:`mtlfw.apps.export`)."""

from mtlfw.apps.export import export, main

__all__ = ["export", "main"]

if __name__ == "__main__":
    main()
