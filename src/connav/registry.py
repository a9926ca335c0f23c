"""Registries that map a name to a class: one for each pluggable part (backbones, planners).

``register(name)`` is a class decorator that checks the class is a subclass of the registry's
base (``TypeError`` otherwise), refuses a name taken already (``ValueError``) and sets
``cls.name``; ``make(name, **kwargs)`` builds one, or raises :class:`ConnavError` listing the
known names.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Generic, TypeVar, cast

from connav.errors import ConnavError

T = TypeVar("T")
C = TypeVar("C", bound=type)


class Registry(Generic[T]):
    def __init__(self, base: Any, kind: str) -> None:
        # ``Any``: the base is usually abstract, which ``type[T]`` would refuse.
        self.base: type = base
        self.kind = kind  # e.g. "backbone", for messages
        self.classes: dict[str, type[T]] = {}

    def register(self, name: str) -> Callable[[C], C]:
        def decorate(cls: C) -> C:
            if not (isinstance(cls, type) and issubclass(cls, self.base)):
                raise TypeError(
                    f"register {self.kind} {name!r}: {cls!r} is not a {self.base.__name__} subclass"
                )
            if name in self.classes:
                raise ValueError(
                    f"{self.kind} name {name!r} is already registered "
                    f"(by {self.classes[name].__name__})"
                )
            cls.name = name  # type: ignore[attr-defined]
            self.classes[name] = cast("type[T]", cls)
            return cls

        return decorate

    def make(self, name: str, **kwargs: Any) -> T:
        try:
            cls = self.classes[name]
        except KeyError:
            known = ", ".join(sorted(self.classes)) or "(none)"
            raise ConnavError(
                f"unknown {self.kind} {name!r}; known {self.kind}s: {known}"
            ) from None
        return cls(**kwargs)
