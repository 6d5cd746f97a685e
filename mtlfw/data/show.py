"""``python -m mtlfw.data.show``: kept as an alias of ``python -m mtlfw.show``; the library
itself imports no app."""

if __name__ == "__main__":
    from mtlfw.apps.show import main

    main()
