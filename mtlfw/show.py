"""``python -m mtlfw.show``: a frame's labels in BEV (the app lives in :mod:`mtlfw.apps.show`)."""

from mtlfw.apps.show import main

if __name__ == "__main__":
    main()
