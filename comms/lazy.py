"""Lazy package exports (PEP 562): a package names what it exports and from which module,
and each name is imported on first use, so importing the package stays light."""

from __future__ import annotations

from importlib import import_module


def lazy_exports(package: str, exports: dict[str, list[str]]):
    """Return ``(__all__, __getattr__, __dir__)`` for a package whose names live in the
    modules ``exports`` maps them from (``{"pkg.module": ["Name", ...]}``)."""
    where = {name: mod for mod, names in exports.items() for name in names}
    names = sorted(where)

    def __getattr__(name: str):
        mod = where.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(mod), name)

    def __dir__():
        return names

    return names, __getattr__, __dir__
