"""What the method registries share: :data:`shields.methods.SHIELD_METHODS` of the built-in
shield and :data:`shields.model_methods.MODEL_METHODS` of the model shield."""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T", bound=type)


def add(registry: dict[str, T], base: type, cls: T) -> T:
    """Put the method class ``cls`` (a subclass of ``base``) into ``registry`` under its
    ``name``; returns ``cls``, so that a registry's ``register`` can be a decorator."""
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise TypeError(f"register takes a {base.__name__} subclass, got {cls!r}")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"{cls.__name__} needs a class attribute name = '...'")
    registry[name] = cls
    return cls
