"""The built-in registrations: importing these modules fills the registries."""


def register_builtin() -> None:
    """Import the built-in backbones, heads, balancers, data sets and labels (idempotent)."""
    import mtlfw.backbones
    import mtlfw.balancers
    import mtlfw.data.datamodule
    import mtlfw.data.labels
    import mtlfw.heads  # noqa: F401
