"""``python -m mtlfw.native``: build the native CPU kernels ahead of use (the app lives in :mod:`mtlfw.apps.native`)."""

from mtlfw.apps.native import main, report

__all__ = ["main", "report"]

if __name__ == "__main__":
    main()
