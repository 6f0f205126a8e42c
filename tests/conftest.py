"""Shared fixtures: the real config, composed and shrunk; temp dirs for records and caches."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from vlmplan.config import register_configs

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
register_configs()
# Derived files (the kinematic chains) in a directory of this test session, not the user's.
os.environ.setdefault("VLMPLAN_CACHE_HOME", tempfile.mkdtemp(prefix="vlmplan-test-cache-"))


def compose_config(overrides: list[str] | None = None) -> DictConfig:
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=overrides or [])


@pytest.fixture
def make_cfg(tmp_path):
    """Compose the real config with overrides, pointed at temp dirs and shrunk to few trials."""

    def _make(*overrides: str) -> DictConfig:
        base = [
            "trials=2",
            f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
            f"cache.dir={tmp_path / 'cache'}",
        ]
        return compose_config(base + list(overrides))

    return _make
