"""The Hydra entry point: ``python -m vlmplan [overrides]``; ``-m`` sweeps.

One job is one scenario (task x model) and planner: it runs the trials, prints the scenario's
metrics and where the records are.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if __name__ == "__main__":  # `python -m vlmplan`: its recorder imports mlflow while this
    from vlmplan.recorder import early  # process imports Hydra and composes the config

    early(sys.argv[1:])

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from vlmplan.config import ConfigError, key_in_overrides, register_configs, validate

if TYPE_CHECKING:
    from vlmplan.run import ScenarioResult

log = logging.getLogger("vlmplan")

register_configs()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from vlmplan import estimate, recorder
    from vlmplan.budget import EXIT_STATUS as BUDGET_EXIT
    from vlmplan.budget import BudgetReached
    from vlmplan.credentials import EnvFileError, install_log_redaction
    from vlmplan.models.base import ModelConfigError, ModelFatalError
    from vlmplan.plugins import PluginError
    from vlmplan.plugins import load as load_plugins
    from vlmplan.render import RendererError, probe_renderer
    from vlmplan.run import ResumeError, prepare_model, run_scenario, warm_up_behind
    from vlmplan.store import TrackingError
    from vlmplan.tasks import get_task

    install_log_redaction()  # Hydra has set up its handlers by now
    try:
        load_plugins(cfg.plugins)  # again in a launcher's worker: a fresh interpreter
        validate(cfg)
        if estimate.wanted(cfg):  # before any model is built: nothing is sent
            recorder.let_go()  # one recorder.early started: nothing is recorded
            estimate.run_estimate(cfg)
            return
        recorder.start(cfg)  # mlflow imports there while this job gets ready
        model = prepare_model(cfg)
        if not cfg.tracking.enabled or recorder.wanted(cfg, started_here=True):
            warm_up_behind(model)  # litellm imports while the renderer and scene are made
        renders = model.takes_images or cfg.record.video
        if renders or (cfg.record.images and cfg.record.scene_views):
            probe_renderer(get_task(cfg.env.id), cfg.render.width, cfg.render.height)
        recorder.prepare(cfg)  # nothing found wrong: the store is opened while the scene builds
    except (ConfigError, ModelConfigError, EnvFileError, RendererError, PluginError) as err:
        log.error("bad configuration: %s", err)
        sys.exit(2)
    except TrackingError as err:  # a replay's source store
        log.error("stopped: %s", err)
        sys.exit(4)
    out_dir = Path(HydraConfig.get().runtime.output_dir)

    try:
        result = run_scenario(cfg, out_dir, model)
    except ModelFatalError as err:  # no retry can fix it: stop the sweep, not only the job
        log.error("stopped: %s", err)
        sys.exit(3)
    except TrackingError as err:
        log.error("stopped: %s", err)
        sys.exit(4)
    except ResumeError as err:
        log.error("stopped: %s", err)
        sys.exit(2)
    except BudgetReached as err:  # budget.usd: the trials not started are not recorded
        log.error("stopped: %s", err)
        sys.exit(BUDGET_EXIT)
    print_result(cfg, result)


def print_result(cfg: DictConfig, result: ScenarioResult) -> None:
    """What a job prints at its end: its metrics, where its records went, its MLflow run."""
    from vlmplan.run import format_metrics
    from vlmplan.scenario import scenario_of
    from vlmplan.uris import redact

    name = scenario_of(cfg).label
    print(f"{name}: {format_metrics(result.metrics)}")
    if result.records:
        print(f"records: {result.out_dir / 'trials'} (trial.json and the PNGs sent, per trial)")
    else:
        print("records: every trial was already recorded (rerun=true runs them again)")
    if result.tracking_uri:
        run = f", scenario run {result.scenario_run_id}" if result.scenario_run_id else ""
        print(f"mlflow: {redact(result.tracking_uri)}, experiment {cfg.tracking.experiment!r}{run}")


def refuse_key_overrides(overrides: list[str]) -> None:
    """A key given as ``model.api_key_env=<the key>`` stops the command (exit 2) before Hydra
    composes, so it reaches no ``.hydra/`` file, ``config.yaml`` or log."""
    problem = key_in_overrides(overrides)
    if problem:
        print(f"bad configuration: {problem}", file=sys.stderr)
        sys.exit(2)


def estimate_overrides(argv: list[str]) -> list[str]:
    """``estimate=<bool>`` is ``estimate.enabled=<bool>`` (the key ``estimate`` is a node, with
    ``estimate.out``); a sweep that asks for an estimate gets the Hydra callback that adds up
    its jobs' figures when it ends (:class:`vlmplan.estimate.SweepTotal`)."""
    from vlmplan.estimate import CALLBACK

    out = []
    for arg in argv:
        key, sep, value = arg.partition("=")
        out.append(f"{key}.enabled={value}" if sep and key.lstrip("+~") == "estimate" else arg)
    asked = any(
        a.lstrip("+~").lower().startswith(("estimate.enabled=true", "estimate.out="))
        and not a.lower().endswith(("=null", "=none"))
        for a in out
    )
    if asked and any(a in ("-m", "--multirun") for a in out):
        out.append(CALLBACK)
    return out


def cli() -> None:
    """``python -m vlmplan``: credentials in a ``tracking.uri=`` override go to MLflow's own
    variables before Hydra writes the overrides into its files, and the plug-ins are imported
    before Hydra composes the config (``vlmplan/plugins.py``)."""
    from vlmplan import plugins, recorder
    from vlmplan.uris import take_credentials

    refuse_key_overrides(sys.argv[1:])
    sys.argv[1:] = estimate_overrides(take_credentials(sys.argv[1:]))
    recorder.early(sys.argv[1:])  # the `vlmplan` script's (python -m vlmplan's started it)
    try:  # before Hydra composes: what a plug-in registers is usable in this command
        plugins.load(plugins.from_argv(sys.argv[1:]))
    except plugins.PluginError as err:
        print(f"bad configuration: {err}", file=sys.stderr)
        sys.exit(2)
    main()


if __name__ == "__main__":
    cli()
