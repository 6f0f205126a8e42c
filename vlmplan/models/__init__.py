"""Planner models: language models through litellm, a local small LLM, and scripted oracles.

Each model family has a config schema (``vlmplan.models.configs``) whose ``_target_`` names
its class; :func:`build_model` instantiates it from the composed config, so there is no ladder
of model names here. Caching is a wrapper any model can have (``vlmplan.models.cache``).
"""

from __future__ import annotations

from omegaconf import DictConfig

from vlmplan.models.base import (
    ModelConfigError,
    ModelFatalError,
    ModelServiceError,
    PlannerModel,
    PlanningContext,
    Query,
    Reply,
)
from vlmplan.models.configs import ModelSchema


def build_model(cfg: DictConfig | ModelSchema, cache_dir: str | None) -> PlannerModel:
    """Build the model its config's ``_target_`` names (``hydra.utils.instantiate``); with a
    cache directory, a model that can answer from the response cache gets it."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        model = instantiate(cfg, _convert_="all")
    except InstantiationException as err:
        cause = err.__cause__
        if isinstance(cause, ModelConfigError):
            raise cause from None
        raise ModelConfigError(f"model.{cfg.id}: cannot build {cfg._target_}: {err}") from err
    if cache_dir:
        from vlmplan.models.cache import with_cache

        model = with_cache(model, cache_dir)
    return model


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
