"""``python -m mtlfw.data.stats``: kept as an alias of ``python -m mtlfw.stats``; the library
itself imports no app (box statistics are :func:`mtlfw.data.statistics.box_statistics`)."""

if __name__ == "__main__":
    from mtlfw.apps.stats import main

    main()
