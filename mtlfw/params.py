"""``python -m mtlfw.params``: parameter counts (the app lives in :mod:`mtlfw.apps.params`)."""

from mtlfw.apps.params import count, main, report

__all__ = ["count", "main", "report"]

if __name__ == "__main__":
    main()
