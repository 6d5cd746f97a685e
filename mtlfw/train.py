"""``python -m mtlfw.train``: train any subset of tasks (the app lives in :mod:`mtlfw.apps.train`)."""

from mtlfw.apps.train import build_datamodule, main, metrics_table, register_builtin, train

__all__ = ["build_datamodule", "main", "metrics_table", "register_builtin", "train"]

if __name__ == "__main__":
    main()
