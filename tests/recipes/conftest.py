"""Fixtures of the recipe and trainer tests."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

RECIPES = Path(__file__).resolve().parents[2] / "recipes"

#: Networks a few thousand parameters large: the recipe's code paths at test speed.
SMALL_NETWORKS = (
    "policy.num_slots=8",
    "policy.core_hidden=[16]",
    "policy.decoder_hidden=8",
    "identifier.num_slots=8",
    "identifier.encoder_hidden=16",
    "identifier.gru_hidden=16",
    "identifier.decoder_hidden=16",
    "logger.progress_bar=false",
)


@pytest.fixture
def small_networks() -> list[str]:
    """``key=value`` items for :data:`SMALL_NETWORKS` (a fresh list per test)."""
    return list(SMALL_NETWORKS)


@pytest.fixture(scope="session")
def load_recipe() -> Callable[[str], ModuleType]:
    """A loader of the scripts in ``recipes/`` (not a package) as modules, by file stem
    (``load_recipe("evaluate")`` runs ``recipes/evaluate.py``'s top level and returns it)."""

    def load(stem: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(stem, RECIPES / f"{stem}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
