"""Fixtures of the recipe and trainer tests."""

from __future__ import annotations

import pytest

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
