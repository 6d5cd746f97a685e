"""A small name -> factory registry, in the spirit of detectron2's."""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterator, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class RegistryError(KeyError):
    """Raised for unknown or duplicate names; its message is the whole explanation."""

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0]) if self.args else ""


class Registry:
    """Maps short names to classes or factory functions.

    Register by decorator or by call::

        HEADS = Registry("head")

        @HEADS.register("fg")
        class ForegroundHead(nn.Module): ...

        HEADS.register("fg2", ForegroundHead)

    Build from a config node ``{name: ..., **kwargs}`` (a dict or an OmegaConf node)::

        head = HEADS.build({"name": "fg", "in_channels": 16})
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Callable[..., Any]] = {}

    def register(self, name: str | None = None, obj: Callable[..., T] | None = None):
        """Register ``obj`` under ``name`` (defaults to ``obj.__name__``).

        Used as ``@reg.register("name")``, ``@reg.register()`` or ``reg.register("name", obj)``.
        A name that is already taken raises :class:`RegistryError`.
        """
        if obj is not None:
            self._add(name or obj.__name__, obj)
            return obj

        def deco(o: Callable[..., T]) -> Callable[..., T]:
            self._add(name or o.__name__, o)
            return o

        return deco

    def _add(self, name: str, obj: Callable[..., Any]) -> None:
        if not isinstance(name, str) or not name:
            raise RegistryError(f"{self.kind} registry: a name must be a non-empty string, got {name!r}")
        if name in self._entries:
            prev = self._entries[name]
            raise RegistryError(
                f"{self.kind} {name!r} is already registered (by {_qualname(prev)}); "
                f"cannot register {_qualname(obj)} under the same name"
            )
        self._entries[name] = obj

    def get(self, name: str) -> Callable[..., Any]:
        """The factory registered under ``name``; unknown names list the known ones."""
        try:
            return self._entries[name]
        except KeyError:
            raise RegistryError(self._unknown_message(name)) from None

    def _unknown_message(self, name: str) -> str:
        names = self.names()
        msg = f"unknown {self.kind} {name!r}; registered {self.kind}s: {', '.join(names) or '(none)'}"
        close = difflib.get_close_matches(str(name), names, n=1, cutoff=0.5)
        if close:
            msg += f". Did you mean {close[0]!r}?"
        return msg

    def build(self, cfg: Mapping[str, Any] | Any, **extra: Any) -> Any:
        """Instantiate from ``{name: ..., **kwargs}``; ``extra`` kwargs are added (and win)."""
        kwargs = config_dict(cfg)
        if "name" not in kwargs:
            raise RegistryError(
                f"{self.kind} config needs a 'name' key naming one of: {', '.join(self.names())}; "
                f"got keys {sorted(kwargs)}"
            )
        name = kwargs.pop("name")
        kwargs.update(extra)
        factory = self.get(name)
        try:
            return factory(**kwargs)
        except TypeError as e:
            raise TypeError(f"building {self.kind} {name!r} ({_qualname(factory)}): {e}") from e

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"

    def unregister(self, name: str) -> None:
        """Remove ``name`` (mostly for tests)."""
        self._entries.pop(name, None)


def config_dict(cfg: Any) -> dict[str, Any]:
    """A config as a plain ``dict``: an OmegaConf ``DictConfig`` resolved, a mapping copied, a
    bare string as ``{"name": ...}``; anything else is an error naming its type."""
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return dict(OmegaConf.to_container(cfg, resolve=True))  # type: ignore[arg-type]
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    if isinstance(cfg, str):
        return {"name": cfg}
    if isinstance(cfg, Mapping):
        return dict(cfg)
    raise TypeError(f"expected a config mapping {{name: ..., **kwargs}} or a name, got {type(cfg).__name__}")


def _qualname(obj: Any) -> str:
    mod = getattr(obj, "__module__", "?")
    return f"{mod}.{getattr(obj, '__qualname__', repr(obj))}"
