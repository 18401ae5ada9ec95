"""The scenarios shipped with mjca (``data/scenarios/*.toml``), listed without importing the
simulator (``mjca simulate --help`` names them)."""

from __future__ import annotations

from importlib import resources

__all__ = ["bundled_scenarios"]


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``data/scenarios/``, sorted."""
    folder = resources.files("mjca.data") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))
