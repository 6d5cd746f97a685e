"""``python -m mtlfw.evaluate``: evaluate a checkpoint (the app lives in :mod:`mtlfw.apps.evaluate`)."""

from mtlfw.apps.common import load_checkpoint
from mtlfw.apps.evaluate import evaluate, main

__all__ = ["evaluate", "load_checkpoint", "main"]

if __name__ == "__main__":
    main()
