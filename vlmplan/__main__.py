"""The Hydra entry point: ``python -m vlmplan [overrides]``; ``-m`` sweeps.

One job is one scenario (task x model) and planner. Until the planning loop lands, a job
renders the initial conditions it would run (views and state text) into its output folder.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from vlmplan.config import ConfigError, register_configs, validate

log = logging.getLogger("vlmplan")

register_configs()


def run_job(cfg: DictConfig, out_dir: Path) -> list[Path]:
    from vlmplan.tasks.show import show

    written: list[Path] = []
    for index in range(cfg.trials):
        written += show(cfg.env.id, index, out_dir, cfg.render.width, cfg.render.height)
    return written


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    try:
        validate(cfg)
    except ConfigError as err:
        log.error("bad configuration: %s", err)
        sys.exit(2)
    from hydra.core.hydra_config import HydraConfig

    out_dir = Path(HydraConfig.get().runtime.output_dir)
    written = run_job(cfg, out_dir)
    log.info("%s: wrote %d files to %s", cfg.env.id, len(written), out_dir)


if __name__ == "__main__":
    main()
