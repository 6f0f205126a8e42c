"""What a job measures: its scenario, with a readable label and a stable key.

A scenario is everything that changes what is measured: the task, the model (its id and every
value that changes its answers), the planner (its class and every field that changes its behaviour), the prompt texts,
the scene's look for a model that takes images (:func:`scene_look`), and the protocol settings
that shape a query or an action (render size, plan cap, motion options, a metric setting that
is not the study's). A code version is recorded beside the key, never in it. Two jobs with
the same key measure the same thing, so their trials are merged by initial condition; two jobs
with different keys never are. Keys that only say *how* a job runs (trials, workers, tracking,
cache, time-outs, retries, where a key is read from) are left out.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, OmegaConf

from vlmplan.planners import build_planner

# Top-level keys that do not change what a trial measures.
NOT_MEASURED = (
    "trials",
    "trial_workers",
    "rerun",
    "tracking",
    "cache",
    "record",
    "env_file",
    "resume",
    "plugins",
    "estimate",
    "budget",
)
# Settings whose default is the study's: part of the key only when set otherwise, so the keys
# of runs recorded before the setting existed stay as they were.
STUDY_DEFAULTS: dict[str, dict[str, Any]] = {"metrics": {"corrections": "per_rule"}}
# The prompt files every planner of a task may fill (the task's own description besides).
PLANNER_TEMPLATES = (
    "planner_open_loop",
    "planner_closed_loop",
    "planner_closed_loop_no_warm_start",
)
# Model keys that change how a request is sent, never what it answers.
MODEL_NOT_MEASURED = (
    "timeout",
    "trial_timeout",
    "num_retries",
    "backoff_base_s",
    "retry_budget_s",
    "retry_after_max_s",
    "price_per_mtok",
    "api_key_env",
    "max_concurrency",
    "tracking_uri",
    "expect_env",
    "expect_planner",
)
# The key's model part names these answer-changing fields, with these values where a model's
# schema has no such field: the fields and defaults of the single model schema the keys were
# first made with, so a store's scenarios keep their keys as schemas change. A field not listed
# here enters the key under its own name.
KEY_MODEL_FIELDS: dict[str, Any] = {
    "name": None,
    "api_base": None,
    "temperature": 0.0,
    "max_tokens": 4096,
    "thinking_budget": None,
    "images": True,
    "seed": 0,
    "swap_prob": 0.0,
    "jitter": 0.0,
    "malformed_prob": 0.0,
    "anchor_prob": 0.0,
    "model_path": None,
    "source": None,
}
# Models whose id says nothing about what answers: labelled by their model string.
GENERIC_MODELS = ("litellm",)


@dataclass(frozen=True)
class Scenario:
    """One scenario: labels for people, a key for the store."""

    task: str  # the task id (the ``env`` of the config and the records)
    model_label: str
    planner_label: str
    key: str  # 16 hex digits, stable across processes and machines
    pair_key: str  # the part shared by every planner of the same task and model (OL -> CL)

    @property
    def label(self) -> str:
        return f"{self.task}/{self.model_label}/{self.planner_label}"


def measured_model(model: dict[str, Any]) -> dict[str, Any]:
    """The answer-changing values; an endpoint by its address alone (a user and password in
    ``api_base`` change no answer, and must never reach a label, a folder name or a key)."""
    from vlmplan.uris import credentials

    out = {k: v for k, v in model.items() if k not in MODEL_NOT_MEASURED and k != "_target_"}
    if out.get("api_base"):
        out["api_base"] = credentials(str(out["api_base"]))[0]
    return out


def prompts_digest(task_id: str) -> str:
    """A digest of the prompt texts a task's planners fill: what the model is asked changes
    what is measured, so an edited prompt file is a new scenario."""
    from importlib.resources import files

    from vlmplan.tasks import get_task

    texts = [get_task(task_id).description()]
    texts += [
        (files("vlmplan") / "prompts" / f"{n}.txt").read_text("utf-8") for n in PLANNER_TEMPLATES
    ]
    return hashlib.sha256("\0".join(texts).encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class ModelFacts:
    """What the scenario needs to know of a model config that only the config layer knows
    (the model schemas and presets, how images are sent): installed by
    :func:`vlmplan.config.register_configs`, so this module imports nothing above it."""

    label: Callable[[dict[str, Any]], str]  # the readable model label
    takes_images: Callable[[dict[str, Any]], bool]  # whether the model is shown the views
    look: Callable[[], dict[str, str]]  # what a model that takes images is shown, beyond the scene


_facts: list[ModelFacts] = []


def install_model_facts(facts: ModelFacts) -> None:
    _facts[:] = [facts]


def model_facts() -> ModelFacts:
    if not _facts:
        raise RuntimeError(
            "vlmplan.config.register_configs() installs the model facts a scenario needs"
        )
    return _facts[0]


def model_label(model: dict[str, Any]) -> str:
    """The model id (its model string where the id is generic), then the answer-changing values
    that differ from the model's preset: ``noisy_oracle[swap_prob=0.5]``."""
    return model_facts().label(model)


def _settings(data: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The protocol settings of the key (render, max_plan_actions, motion, ...), and apart
    from them the settings of how trials are scored that differ from the study's
    (:data:`STUDY_DEFAULTS`): those change the scenario, not the model's answers, so planners
    scored either way still share their first answers (the pair key)."""
    settings = {str(k): v for k, v in data.items() if k != "env"}
    scoring = {}
    for name, default in STUDY_DEFAULTS.items():
        value = settings.pop(name, default)
        if value != default:
            scoring[name] = value
    return settings, scoring


def _digest(value: Any) -> str:
    blob = json.dumps(value, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


def scenario_of(cfg: DictConfig) -> Scenario:
    """The scenario a composed config measures."""
    data = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(data, dict)
    for key in NOT_MEASURED:
        data.pop(key, None)
    model = {**KEY_MODEL_FIELDS, **measured_model(dict(data.pop("model")))}
    data.pop("planner")
    planner = build_planner(cfg.planner)
    env = str(cfg.env.id)
    settings, scoring = _settings({str(k): v for k, v in data.items()})
    pair = {"env": env, "model": model, "settings": settings, "prompts": prompts_digest(env)}
    facts = model_facts()
    if facts.takes_images(OmegaConf.to_container(cfg.model, resolve=True)):  # type: ignore[arg-type]
        pair["look"] = facts.look()
    pair_key = _digest(pair)
    return Scenario(
        task=env,
        model_label=model_label(OmegaConf.to_container(cfg.model, resolve=True)),  # type: ignore[arg-type]
        planner_label=planner.label,
        key=_digest({"pair": pair_key, "planner": planner.key_part(), **scoring}),
        pair_key=pair_key,
    )
