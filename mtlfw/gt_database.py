"""``python -m mtlfw.gt_database``: build the ground-truth sampling database of a data set (the
app lives in :mod:`mtlfw.apps.gt_database`)."""

from mtlfw.apps.gt_database import main

if __name__ == "__main__":
    main()
