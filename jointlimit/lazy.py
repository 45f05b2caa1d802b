"""Names of a package imported on first use (PEP 562), for the packages' ``__init__``.

A package lists the names whose modules are costly to import (the training modules load
JAX) with the submodule that holds each, and :func:`lazy_names` gives the module-level
``__getattr__`` and ``__dir__`` that import them when first asked for.
"""

from __future__ import annotations

# Nothing is imported here at module level (``importlib`` and ``collections`` cost a few
# milliseconds): ``import jointlimit`` must stay quick for the command line's start-up.


def lazy_names(package: str, homes: dict[str, str], public) -> tuple[object, object]:
    """``(__getattr__, __dir__)`` for ``package`` (its ``__name__``): each name of
    ``homes`` is imported from its (relative) submodule when first asked for and kept in
    the package's namespace; ``public`` is the package's ``__all__``."""

    def __getattr__(name: str):
        home = homes.get(name)
        if home is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        import importlib

        module = importlib.import_module(package)
        value = getattr(importlib.import_module(home, package), name)
        setattr(module, name, value)
        return value

    def __dir__() -> list[str]:
        import importlib

        return sorted(set(vars(importlib.import_module(package))) | set(public))

    return __getattr__, __dir__
