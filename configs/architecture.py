"""The rows of the world model's architecture table (`experiments/architecture_table.py`).

Every row is the `cpu_icl` preset (`configs/world_model.py`) with a few fields changed, trained
with the same recipe for the same number of steps, seed 0, and evaluated on the same 200
held-out episodes. Three rows apply the paper's Table 2 ablations to it; three remove one of the
additions that are not in the paper; `cpu_icl` itself is the reference.

The paper's ablations, scaled to the recipe:

* `gru_backbone`: the Transformer replaced by a stack of GRUs. The paper's is 3 layers of 512
  against its 256-wide Transformer; ours is twice the Transformer's width too, 3 layers of 256.
* `linear_head`: no GRU in the observation head (the dimensions of o_{t+1} independent given
  e_t). The copy-and-edit inputs feed that GRU, so the row has no copy-and-edit head either.
* `gru_head`: no final linear layer (the GRU alone reads e_t). The paper trained it with a GRU
  of 64 and a learning rate 5x lower (2e-5 against 1e-4); so does this row (2e-4 against 1e-3).

Quoted (paper, Table 2; validation entropy in nats per step): original 1.31 (chemistry part
0.066), GRU backbone 1.37 (0.11), no GRU in the head 1.61, no final linear layer 2.25.
"""

from __future__ import annotations

from typing import NamedTuple

import ml_collections

from configs import world_model


class Row(NamedTuple):
  label: str
  model: dict
  train: dict = {}


ROWS = {
    "cpu_icl": Row("cpu_icl (outcome memory, copy-and-edit head, action features)", {}),
    "gru_backbone": Row("GRU backbone (3 x 256) instead of the Transformer",
                        dict(backbone="gru", rnn_layers=3, rnn_dim=256)),
    "linear_head": Row("no GRU in the observation head (linear only; no copy-and-edit)",
                       dict(obs_head="linear", copy_edit_head=False)),
    "gru_head": Row("no final linear layer (GRU only, 64 wide, learning rate / 5)",
                    dict(obs_head="gru", gru_hidden=64), dict(learning_rate=2e-4)),
    "no_memory": Row("without the outcome memory", dict(outcome_memory=False)),
    "no_copy_edit": Row("without the copy-and-edit head", dict(copy_edit_head=False)),
    "no_action_features": Row("without the action features", dict(action_features=False)),
}

# The paper's Table 2, quoted: total, chemistry part (None where not given).
PAPER_ROWS = {
    "original": (1.31, 0.066),
    "GRU backbone": (1.37, 0.11),
    "no GRU in the observation head": (1.61, None),
    "no final linear layer": (2.25, None),
}
# Which of our rows applies which paper ablation (the paper's loss order: first < second < third).
PAPER_ORDER = ("gru_backbone", "linear_head", "gru_head")


def get_config(row: str, num_steps: int) -> ml_collections.ConfigDict:
  """The training config of `row` for `num_steps` steps: the `cpu_icl` preset with the row's
  changes. Its warm-up and cool-down keep their shares of the preset's 6,000 steps."""
  if row not in ROWS:
    raise ValueError(f"unknown architecture row {row!r}; expected one of {tuple(ROWS)}")
  if not isinstance(num_steps, int) or num_steps < 10:
    raise ValueError(f"num_steps={num_steps!r}; expected an int >= 10")
  c = world_model.get_config("cpu_icl")
  full = c.train.num_steps
  c.model.update(ROWS[row].model)
  c.train.update(ROWS[row].train)
  c.train.update(num_steps=num_steps,
                 warmup_steps=round(c.train.warmup_steps * num_steps / full),
                 decay_steps=round(c.train.decay_steps * num_steps / full),
                 eval_every=max(1, num_steps // 6), checkpoint_every=max(1, num_steps // 12))
  c.preset = f"cpu_icl/{row}"
  return c
