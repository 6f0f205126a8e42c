"""Planner models: language models through litellm, a local small LLM, and scripted oracles.

Each model class is named by ``_target_`` in its ``conf/model/*.yaml`` and built from that
config by :func:`build_model`; there is no ladder of model names here.
"""

from __future__ import annotations

from typing import Any

from hydra.utils import get_class
from omegaconf import DictConfig, OmegaConf

from vlmplan.models.base import (
    ModelConfigError,
    ModelFatalError,
    ModelServiceError,
    PlannerModel,
    PlanningContext,
    Query,
    Reply,
)


def build_model(cfg: DictConfig, cache_dir: str | None, **extra: Any) -> PlannerModel:
    """Build the model that ``cfg._target_`` names, from the model's own config values."""
    try:
        cls = get_class(cfg._target_)
    except Exception as err:
        raise ModelConfigError(f"model.{cfg.id}: cannot load {cfg._target_}: {err}") from err
    options = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(options, dict)
    options.pop("_target_", None)
    return cls(options, cache_dir=cache_dir, **extra)


__all__ = [
    "ModelConfigError",
    "ModelFatalError",
    "ModelServiceError",
    "PlannerModel",
    "PlanningContext",
    "Query",
    "Reply",
    "build_model",
]
