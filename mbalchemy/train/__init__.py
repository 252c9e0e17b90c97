"""World-model training: losses in the paper's unit, state, data-parallel loop."""

from mbalchemy.train.losses import (CHEMISTRY_DIMS, split_by_trial, split_nll, trial_of_prediction,
                                    trial_start_mask)
from mbalchemy.train.loop import (
    NonFiniteLossError, build, checkpoint_manager, evaluate, init_state, loss_parts,
    make_train_step, make_update, num_microbatches, restore_params, saved_config,
    train)
from mbalchemy.train.metrics import read_metrics
from mbalchemy.train.run_config import upgrade_saved_config
from mbalchemy.train.quiet import quiet_checkpoint_logs
from mbalchemy.sharding import data_mesh
from mbalchemy.train.state import TrainState, learning_rate_schedule, make_optimizer
from mbalchemy.train.validation import evaluate_bayes

__all__ = [
    "CHEMISTRY_DIMS", "NonFiniteLossError", "TrainState", "build", "checkpoint_manager", "data_mesh",
    "evaluate", "evaluate_bayes", "init_state", "learning_rate_schedule", "loss_parts", "make_optimizer",
    "make_train_step", "make_update", "num_microbatches", "quiet_checkpoint_logs",
    "read_metrics", "restore_params", "saved_config", "split_by_trial", "split_nll", "train", "trial_of_prediction",
    "trial_start_mask", "upgrade_saved_config",
]
