"""Mirrors of a run's per-epoch metrics (its metrics.jsonl stays the record):
TensorBoard event files and an offline Weights & Biases run. The Rust trainer
creates one mirror per `--log` choice and calls `log(step, scalars)` after every
epoch and `close()` at the end of the run.

Both packages come from the registry into the venv (python/requirements.txt). W&B
runs offline: nothing leaves the machine; `wandb sync DIR/wandb/offline-run-*`
uploads a run when the user wants it there.
"""

import json
import os


class TensorBoardMirror:
    """Scalars as TensorBoard event files in `logdir` (`tensorboard --logdir ...`)."""

    def __init__(self, logdir, run_name, config_json):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as e:  # torch is always there; the writer needs the tensorboard package
            raise RuntimeError(
                f"--log tensorboard needs the tensorboard package ({e}); run `make setup` "
                "or `.venv/bin/pip install tensorboard`"
            ) from e
        self.writer = SummaryWriter(log_dir=logdir)
        self.writer.add_text("config", "```\n" + json.dumps(json.loads(config_json), indent=2) + "\n```", 0)
        self.writer.add_text("run", run_name, 0)

    def log(self, step, scalars):
        for tag, value in scalars.items():
            self.writer.add_scalar(tag, value, step)
        # Flushed every epoch so that a crashed run keeps what it had.
        self.writer.flush()

    def close(self):
        self.writer.close()


class WandbMirror:
    """Scalars as an offline W&B run under `dir/wandb/offline-run-*`."""

    def __init__(self, dir, run_name, config_json):
        try:
            import wandb
        except ImportError as e:
            raise RuntimeError(
                f"--log wandb needs the wandb package ({e}); run `make setup` or `.venv/bin/pip install wandb`"
            ) from e
        os.makedirs(dir, exist_ok=True)
        os.environ.setdefault("WANDB_SILENT", "true")
        self.run = wandb.init(
            mode="offline", dir=dir, project="coinbench", name=run_name, config=json.loads(config_json)
        )

    def log(self, step, scalars):
        self.run.log(dict(scalars), step=step)

    def close(self):
        self.run.finish()


MIRRORS = {"tensorboard": TensorBoardMirror, "wandb": WandbMirror}


def open_mirror(kind, dir, run_name, config_json):
    return MIRRORS[kind](dir, run_name, config_json)
