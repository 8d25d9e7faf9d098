"""The run's logger (``cfg.logger``): wandb (offline by default), csv, or none."""
from __future__ import annotations

import os
import time
from pathlib import Path

__all__ = ["cfg_to_dict", "make_logger"]


def make_logger(cfg, run_dir: Path, exp_name: str, wandb_id: str | None = None):
    """torchrl logger from ``cfg.logger``: wandb (offline by default), csv, or none.

    ``wandb_id`` continues that wandb run (a resumed training logs to the run it started)."""
    backend = cfg.logger.backend
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger
        return CSVLogger(exp_name=exp_name, log_dir=str(run_dir))
    from torchrl.record.loggers import WandbLogger
    os.environ.setdefault("WANDB_SILENT", "true")
    def make(run_id):
        return WandbLogger(exp_name=exp_name, offline=cfg.logger.mode == "offline",
                           save_dir=str(run_dir), project=cfg.logger.project,
                           config=dict(cfg_to_dict(cfg)), log_env_packages=False, id=run_id)

    # a killed run's wandb-core process keeps its run id "in use" for a few seconds after the
    # kill: a resume started at once waits for it, then falls back to a new run id
    for attempt in range(WANDB_RESUME_TRIES):
        try:
            return make(wandb_id)
        except Exception as err:  # wandb's ServerResponseError
            if wandb_id is None or "in use" not in str(err):
                raise
            time.sleep(2.0)
    print(f"[wandb] run id {wandb_id} still in use after {2 * WANDB_RESUME_TRIES} s; "
          "logging the resumed run to a new wandb run", flush=True)
    return make(None)


WANDB_RESUME_TRIES = 15


def cfg_to_dict(cfg) -> dict:
    from omegaconf import OmegaConf
    return OmegaConf.to_container(cfg, resolve=True)
