"""``python -m mtlfw.stats``: box statistics -> anchor config (the app lives in :mod:`mtlfw.apps.stats`)."""

from mtlfw.apps.stats import main

if __name__ == "__main__":
    main()
