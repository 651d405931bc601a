"""Lazy package exports: public names loaded from their modules on first access.

Part of the foundation: ``cbct``, ``robots`` and ``planning`` each list ``name -> module`` and
get ``__getattr__`` / ``__dir__`` from :func:`lazy_exports`, so importing a package (or one of
its foundation modules) loads nothing else until a name is used.
"""

from __future__ import annotations

from importlib import import_module

__all__ = ["lazy_exports"]


def lazy_exports(package: str, table: dict[str, str], eager: tuple[str, ...] = (),
                 removed: dict[str, str] | None = None):
    """``(__getattr__, __dir__)`` for the package named ``package``.

    ``table`` maps each public name to the module that defines it; ``eager`` lists names the
    package defines itself (shown by ``dir``).  A loaded name is cached in the package's globals.
    ``removed`` maps names that are gone to what to use instead: asking for one raises an
    ``AttributeError`` that says so.
    """

    def __getattr__(name):
        module = table.get(name)
        if module is None:
            if removed and name in removed:
                raise AttributeError(f"{package}.{name} was removed: {removed[name]}")
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(module), name)
        vars(import_module(package))[name] = value
        return value

    def __dir__():
        return sorted({*vars(import_module(package)), *table, *eager})

    return __getattr__, __dir__
