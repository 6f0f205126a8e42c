"""Config schemas: dataclasses in Hydra's ConfigStore, so a wrong key or type fails at
composition with the key named, and :func:`validate` checks ranges before any trial runs."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from vlmplan import planners, plugins
from vlmplan.models.configs import SCHEMAS, ModelSchema
from vlmplan.scenario import GENERIC_MODELS, ModelFacts, install_model_facts, measured_model


@dataclass
class EnvConfig:
    id: str = MISSING  # a registered task id


@dataclass
class TrackingConfig:
    uri: str | None = None  # default: sqlite:///mlflow.db in the working directory
    experiment: str = "vlmplan"
    enabled: bool = True  # false: trial.json files only, no MLflow
    wait_s: float = 120.0  # the longest any wait on the store may take (retries included)
    # who writes the records: auto (a process of their own for a job of `python -m vlmplan`,
    # the job's process for a library call), process, or inline (vlmplan/recorder.py)
    recorder: str = "auto"


@dataclass
class ResumeConfig:
    # false: resuming a scenario recorded by another code version warns and names the versions
    # (the summary's code_versions column lists them); true: such a resume is refused (exit 2)
    strict: bool = False


@dataclass
class CacheConfig:
    dir: str = ".vlmplan_cache"
    enabled: bool = True
    # views drawn before, by scene state (views.sqlite in dir), at most this many megabytes;
    # the least recently used go first; 0: every view is drawn (vlmplan.planning.view_cache)
    views_mb: int = 2048


@dataclass
class RenderConfig:
    width: int = 640
    height: int = 480


@dataclass
class MotionConfig:
    # false (the study's semantics): a released object settles where physics puts it and the
    # place succeeds; true (stricter): a release after which it tips, slides or pushes a
    # neighbour is rejected and rolled back, a failed action the planner is told about
    release_checks: bool = False


@dataclass
class MetricsConfig:
    # how corrections are counted between planning iterations: "per_rule" (each rule that
    # flips; the default) or "net" (the change in the number of violated rules, the study's
    # words); part of the scenario key when not the default (vlmplan.metrics.CORRECTION_MODES)
    corrections: str = "per_rule"


@dataclass
class RecordConfig:
    video: bool = False  # an animated GIF of the executed motion (front view) per trial
    video_fps: float = 4.0  # frames per second of robot time
    images: bool = True  # store the PNGs sent to the model (and the scene views below)
    # the start and end front views for the report's scene figure; null: where the model takes
    # images (its renderer exists); true also for a text-only model (one renderer per thread)
    scene_views: bool | None = None
    storyboard: bool = True  # storyboard.png: each query's view, plan and action outcomes
    trial_page: bool = True  # trial.html: each query's views, prompt, reply, plan change, actions


@dataclass
class EstimateConfig:
    # true: print the sweep's expected and worst-case queries, tokens, cost and time, send
    # nothing and run no trial (vlmplan/estimate.py). On the command line ``estimate=true`` is
    # this key: ``python -m vlmplan`` reads it as estimate.enabled=true before Hydra composes
    enabled: bool = False
    out: str | None = None  # also write the figures to this JSON file (implies enabled)


@dataclass
class BudgetConfig:
    # the most USD a sweep may spend: no trial starts once the spent money plus the worst case
    # of the trials in flight would pass it (vlmplan/budget.py); the job then exits 5
    usd: float | None = None


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelSchema = MISSING  # one of the schemas in vlmplan.models.configs
    planner: Any = MISSING  # a planner class's schema (vlmplan.planners), set by its preset
    trials: int = 50  # how many of the 50 initial conditions, from the first
    # trials of one job run at once, in threads; auto: min(trials, model.max_concurrency) for
    # a model behind an API (one with a max_concurrency), whose requests in flight the jobs
    # running at once on this machine share (auto_in_flight), else 1 (resolved_trial_workers)
    trial_workers: int | str = "auto"
    rerun: bool = False  # true: run again trials already recorded as finished
    max_plan_actions: int = 200  # a longer plan is cut, with a note in the trial record
    env_file: str | None = None  # a .env file with API keys (the environment wins)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    resume: ResumeConfig = field(default_factory=ResumeConfig)
    cache: CacheConfig = field(default_factory=CacheConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    # modules imported before the config is composed: they may register planners, metrics,
    # models and tasks (vlmplan/plugins.py); never part of the scenario key
    plugins: list[str] = field(default_factory=list)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)  # never in the key
    budget: BudgetConfig = field(default_factory=BudgetConfig)  # never in the key


# Hydra's config folder: the presets (conf/model/<id>.yaml) whose values a model label compares
# with. The config layer is the one that reads it.
CONF_DIR = Path(__file__).resolve().parents[1] / "conf"


def _preset(model_id: str, target: str | None) -> dict[str, Any]:
    """The model preset's values: ``conf/model/<id>.yaml`` over the defaults of the schema
    whose ``_target_`` built the model."""
    path = CONF_DIR / "model" / f"{model_id}.yaml"
    preset = OmegaConf.load(path) if path.exists() else OmegaConf.create()
    assert isinstance(preset, DictConfig)
    named = [d for d in preset.pop("defaults", []) if isinstance(d, str) and d in SCHEMAS]
    schema = next((s for s in SCHEMAS.values() if s._target_ == target), None)
    if schema is None and named:  # a model config without its _target_: the preset's schema
        schema = SCHEMAS[named[0]]
    base = OmegaConf.structured(schema) if schema is not None else OmegaConf.create()
    merged = OmegaConf.merge(base, preset)
    data = OmegaConf.to_container(merged, resolve=False, throw_on_missing=False)
    assert isinstance(data, dict)
    return {str(k): v for k, v in data.items()}


def _model_label(model: dict[str, Any]) -> str:
    """The model id (its model string where the id is generic), then the answer-changing values
    that differ from the model's preset: ``noisy_oracle[swap_prob=0.5]``."""
    model_id = str(model["id"])
    generic = model_id in GENERIC_MODELS and model.get("name")
    base = str(model["name"]) if generic else model_id
    preset = _preset(model_id, model.get("_target_"))
    changed = sorted(
        f"{k}={v}"
        for k, v in measured_model(model).items()
        if k != "id" and not (generic and k == "name") and preset.get(k, "??") != v
    )
    return f"{base}[{','.join(changed)}]" if changed else base


def takes_images(model: dict[str, Any]) -> bool:
    """Whether the configured model is shown the views (its schema says it can see, and its
    ``images`` is not off); a model of no known schema, by its ``images`` value."""
    schema = next((s for s in SCHEMAS.values() if s._target_ == model.get("_target_")), None)
    if schema is None:
        return bool(model.get("images", False))
    return schema.sees_images and bool(model.get("images", True))


def scene_look() -> dict[str, str]:
    """What a model that takes images is shown, beyond the scene: the version of the objects'
    visual assets and lighting, and the detail the images are sent at."""
    from vlmplan.planning.prompts import IMAGE_DETAIL
    from vlmplan.tasks import LOOK_VERSION

    return {"assets": LOOK_VERSION, "detail": IMAGE_DETAIL}


def install_facts() -> None:
    """What a scenario needs to know of a model config (``scenario.ModelFacts``): installed
    when this module is imported, so any process that composes or runs a config has them
    (a launcher's worker too, which never imports the command's module)."""
    install_model_facts(ModelFacts(_model_label, takes_images, scene_look))


def register_configs() -> None:
    from vlmplan import lanes
    from vlmplan.jobdir import register_resolvers

    register_resolvers()  # the job folders' ${vlmplan.pid:} and ${vlmplan.model_dir:}
    lanes.register_resolver()  # the default launcher's ${vlmplan.jobs:}
    install_facts()
    planners.load_all()
    planners.register_schemas()  # planner/<schema>_schema, which the presets name
    plugins.after_load(planners.register_schemas)  # and those a plug-in defines
    store = ConfigStore.instance()
    store.store(name="vlmplan_schema", node=Config)
    for name, schema in SCHEMAS.items():
        store.store(group="model", name=name, node=schema)


class ConfigError(ValueError):
    """A composed config whose values are out of range; names the key and what is allowed."""


def validate(cfg: DictConfig) -> None:
    """Range and id checks that types alone cannot express; raises :class:`ConfigError`."""
    from vlmplan.tasks import task_ids

    if cfg.env.id not in task_ids():
        raise ConfigError(f"env.id={cfg.env.id!r} is not a task; allowed: {', '.join(task_ids())}")
    if not 1 <= cfg.trials <= 50:
        raise ConfigError(
            f"trials={cfg.trials} is out of range; allowed: 1 to 50 (initial conditions per task)"
        )
    resolved_trial_workers(cfg)  # raises for a value that is neither auto nor at least 1
    check_planner(cfg.planner)
    for key in ("timeout", "trial_timeout", "retry_budget_s", "retry_after_max_s"):
        if key in cfg.model and not cfg.model[key] > 0:
            raise ConfigError(f"model.{key}={cfg.model[key]} must be a positive number of seconds")
    if "num_retries" in cfg.model and cfg.model.num_retries < 0:
        raise ConfigError(f"model.num_retries={cfg.model.num_retries} must be 0 or more")
    if cfg.max_plan_actions < 1:
        raise ConfigError(f"max_plan_actions={cfg.max_plan_actions} must be at least 1")
    from vlmplan.metrics import CORRECTION_MODES

    if cfg.metrics.corrections not in CORRECTION_MODES:
        raise ConfigError(
            f"metrics.corrections={cfg.metrics.corrections!r}; allowed: "
            + ", ".join(CORRECTION_MODES)
        )
    if cfg.tracking.recorder not in ("auto", "process", "inline"):
        raise ConfigError(
            f"tracking.recorder={cfg.tracking.recorder} must be auto, process or inline"
        )
    if not (math.isfinite(cfg.tracking.wait_s) and cfg.tracking.wait_s > 0):
        raise ConfigError(
            f"tracking.wait_s={cfg.tracking.wait_s} must be a positive, finite number of seconds"
        )
    check_render(cfg.render)
    check_model(cfg.model)
    check_tracking(cfg.tracking)
    check_budget(cfg)


def resolved_trial_workers(cfg: DictConfig) -> int:
    """How many trials of the job run at once: ``trial_workers`` as given, or for ``auto``
    ``min(trials, model.max_concurrency)`` where the model has a concurrency limit (a model
    behind an API), else 1 (a scripted model gains nothing from threads, nor a local one on a
    few cores). The one reading of ``trial_workers``; raises :class:`ConfigError`."""
    value = cfg.trial_workers
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if isinstance(value, str):
        if value.strip().lower() != "auto":
            raise ConfigError(f"trial_workers={value!r}; allowed: auto or an integer, at least 1")
        limit = cfg.model.get("max_concurrency")
        return 1 if limit is None else max(1, min(int(cfg.trials), int(limit)))
    if value < 1:
        raise ConfigError(f"trial_workers={value} must be at least 1 (or auto)")
    return int(value)


def auto_in_flight(cfg: DictConfig, lanes: int | None = None) -> int | None:
    """The most requests the job has in flight at once under ``trial_workers=auto``: its share
    of ``model.max_concurrency``, ``max_concurrency // lanes`` (at least 1), where ``lanes``
    is the number of the sweep's jobs running at once on this machine (default: the
    launcher's, ``lanes.local_lanes``), so the machine's requests stay within the limit. None
    (no bound beyond the trial threads) for an integer ``trial_workers`` and for a model
    without a limit."""
    limit = cfg.model.get("max_concurrency")
    if limit is None or str(cfg.trial_workers).strip().lower() != "auto":
        return None
    if lanes is None:
        from vlmplan.lanes import local_lanes

        lanes = local_lanes()
    return max(1, int(limit) // max(1, lanes))


def check_budget(cfg: DictConfig) -> None:
    """``budget.usd``: a finite amount >= 0, shared by a sweep's jobs through the store."""
    usd = cfg.budget.usd
    if usd is None:
        return
    if not (math.isfinite(usd) and usd >= 0):
        raise ConfigError(f"budget.usd={usd} must be a finite amount of USD, 0 or more")
    if not cfg.tracking.enabled:
        raise ConfigError(
            "budget.usd needs tracking.enabled=true: a sweep's jobs share what they spent "
            "through the tracking store"
        )


# A view's size in pixels: MuJoCo's offscreen buffer is made that size, and past a few thousand
# pixels software GL cannot make it (20000 wide: "framebuffer is not complete") or takes
# gigabytes; the study renders 640x480.
RENDER_PX = (16, 4096)
_VARIABLE_NAME = re.compile(r"[A-Z_][A-Z0-9_]*")
API_KEY_ENV_OVERRIDE = "model.api_key_env"


def check_planner(planner: DictConfig) -> None:
    """The planner its ``_target_`` names can be built, and its values are possible."""
    try:
        planners.build_planner(planner).check()
    except ValueError as err:
        raise ConfigError(str(err)) from None
    except Exception as err:  # a _target_ that names no planner, or fields it does not take
        raise ConfigError(
            f"planner._target_={planner.get('_target_')!r}: cannot build the planner: {err}"
        ) from None


def check_render(render: DictConfig) -> None:
    """``render.width`` and ``render.height`` within :data:`RENDER_PX`."""
    low, high = RENDER_PX
    for key in ("width", "height"):
        if not low <= render[key] <= high:
            raise ConfigError(
                f"render.{key}={render[key]} is out of range; allowed: {low} to {high} pixels "
                "(the size of MuJoCo's offscreen buffer; the study renders 640x480)"
            )


def check_model(model: DictConfig) -> None:
    """The request settings that types do not bound: back-off, reply limit, prices, key name."""
    if "backoff_base_s" in model and not model.backoff_base_s >= 0:
        raise ConfigError(
            f"model.backoff_base_s={model.backoff_base_s} must be 0 or more seconds "
            "(the first retry's wait)"
        )
    if "max_concurrency" in model and not model.max_concurrency >= 1:
        raise ConfigError(
            f"model.max_concurrency={model.max_concurrency} must be at least 1 (the requests "
            "this machine's jobs have in flight together under trial_workers=auto)"
        )
    if "max_tokens" in model and not model.max_tokens >= 1:
        raise ConfigError(
            f"model.max_tokens={model.max_tokens} must be at least 1 (the reply's token limit)"
        )
    price = model.get("price_per_mtok")
    if price is not None and not _is_price(price):
        raise ConfigError(
            f"model.price_per_mtok={list(price)}; allowed: [input, output], two finite numbers "
            ">= 0 (USD per million tokens), or null (priced by litellm's table, if at all)"
        )
    name = model.get("api_key_env")
    if name is not None and api_key_env_problem(str(name)):
        raise ConfigError(api_key_env_problem(str(name)))


def _is_price(price: Sequence[float]) -> bool:
    return len(price) == 2 and all(math.isfinite(p) and p >= 0 for p in price)


def api_key_env_problem(value: str) -> str | None:
    """Why ``value`` cannot be ``model.api_key_env`` (None: it can): it must be the name of the
    variable that holds the key, never the key. The message never repeats the value."""
    random_part = any(  # like AKIAIOSFODNN7EXAMPLE: capitals and digits, no word breaks
        len(part) >= 16 and re.search("[0-9]", part) and re.search("[A-Z]", part)
        for part in value.split("_")
    )
    if _VARIABLE_NAME.fullmatch(value) and not random_part:
        return None
    return (
        f"{API_KEY_ENV_OVERRIDE} must be the name of the environment variable that holds the "
        "key (capitals, digits and _, such as OPENAI_API_KEY), not the key: set the variable "
        "(or put it in an env_file) and pass its name; the value given looks like a key and "
        "is not repeated here"
    )


def key_in_overrides(overrides: Sequence[str]) -> str | None:
    """Before Hydra composes (and writes its ``.hydra/`` files and log): the problem with a
    ``model.api_key_env=...`` override whose value looks like a key, else None. A sweep's
    values (``A,B``) are checked each."""
    for override in overrides:
        key, sep, value = override.lstrip("+~").partition("=")
        if not sep or key != API_KEY_ENV_OVERRIDE:
            continue
        for each in value.split(","):
            each = each.strip().strip("'\"")
            if each and each.lower() not in ("null", "none") and api_key_env_problem(each):
                return api_key_env_problem(each)
    return None


def check_tracking(tracking: DictConfig) -> None:
    """A named experiment, and a store vlmplan can use: SQLite or a tracking server, never
    MLflow's file store (a folder of files), which MLflow 3 refuses for tracking."""
    if not str(tracking.experiment).strip():
        raise ConfigError(
            f"tracking.experiment={tracking.experiment!r} must name an MLflow experiment "
            "(default: vlmplan)"
        )
    if not tracking.enabled:
        return
    from vlmplan.uris import FILE_STORE_REFUSED, file_store, redact, resolve_uri

    uri = resolve_uri(tracking.uri)
    if file_store(uri):
        where = "MLFLOW_TRACKING_URI" if os.environ.get("MLFLOW_TRACKING_URI") else "tracking.uri"
        raise ConfigError(
            f"{where}={redact(uri)} is {FILE_STORE_REFUSED} (tracking.uri=null: mlflow.db in the "
            "directory the command runs from; tracking.enabled=false: trial.json files only)"
        )


# -- what a plug-in registers (vlmplan/plugins.py) ----------------------------------------------
def planner_preset(name: str, planner: planners.Planner) -> None:
    """``planner=<name>``: a preset of a planner class (an instance with its fields set)."""
    _store("planner", name, planner)


def model_preset(name: str, schema: ModelSchema) -> None:
    """``model=<name>``: a preset of a model schema (an instance of a :class:`ModelSchema`
    subclass whose ``_target_`` names the model class)."""
    SCHEMAS.setdefault(f"{name}_schema", type(schema))
    _store("model", name, schema)


def env_preset(task_id: str) -> None:
    """``env=<task id>``: the config of a task registered with ``vlmplan.tasks.register_task``."""
    _store("env", task_id, {"id": task_id})


def _store(group: str, name: str, node: Any) -> None:
    conf = OmegaConf.create(node) if isinstance(node, dict) else OmegaConf.structured(node)
    OmegaConf.set_readonly(conf, False)
    ConfigStore.instance().store(group=group, name=name, node=conf)


install_facts()
