"""Two diagnostic trainings of a config's model (BUILD.md, the diagnostics of 2026-12-14); not part of the pipeline.

  python experiments/diagnose_world_model.py --mode=oracle_input --steps=3000 --output=runs/oracle_input.jsonl
  python experiments/diagnose_world_model.py --mode=prefix --prefix=20 --batch=160 --steps=3000 --output=runs/prefix20.jsonl

* `oracle_input`: every token also gets Dense(true chemistry) (potion permutation one-hot,
  potion and stone signs, the 12 edges: 27 features). Nothing is left to infer, so its
  validation entropy after N steps bounds what in-context inference could buy in N steps.
* `prefix`: trains on the first `--prefix` steps of each episode only (a shorter history: less
  for attention to search), `--batch` episodes per step. Validation still runs on whole episodes;
  the figure to watch is the chemistry part of trial 1 (`chem_by_trial[0]`).

Both use `train.make_update`'s loss and Adam (warmup from the config, constant rate after it,
no cool-down) on one device, and print and append a JSON line every `--every` steps: the split
validation entropy (`--val_episodes` held-out episodes) and the chemistry part per trial in nats
per predicted step of the trial.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)
from ml_collections import config_flags
from tqdm import tqdm

from mbalchemy import data, train
from mbalchemy import model as wm
from mbalchemy.env import constants as C
from mbalchemy.env import chemistry as chem_lib
from mbalchemy.model import inference
from mbalchemy.train import losses

_CONFIG = cli.config_flag(config_flags.DEFINE_config_file, "config", "configs/world_model.py:cpu",
                          "Model config.")
_MODE = flags.DEFINE_enum("mode", "oracle_input", ["oracle_input", "prefix"], "Which diagnostic.")
_STEPS = flags.DEFINE_integer("steps", 3000, "Optimisation steps.", lower_bound=1)
_PREFIX = flags.DEFINE_integer("prefix", 20, "--mode=prefix: steps of each episode trained on.",
                               lower_bound=1, upper_bound=200)
_BATCH = flags.DEFINE_integer("batch", None, "Episodes per step (default: the config's).")
_EVERY = flags.DEFINE_integer("every", 250, "Validate every this many steps.", lower_bound=1)
_VAL = flags.DEFINE_integer("val_episodes", 200, "Validation episodes (multiple of 25).",
                            lower_bound=25)
_OUTPUT = flags.DEFINE_string("output", None, "JSON-lines file (appended).", required=True)

_CHEM_FEATURES = 9 + 18  # one-hot potion permutation + potion signs, stone signs, 12 edges.
# (vertex, axis) of each cube edge: edges[u, axis] with u ^ v = 1 << axis.
_EDGE_VERTEX = C.CUBE_EDGES[:, 0]
_EDGE_AXIS = np.log2(C.CUBE_EDGES[:, 1] ^ C.CUBE_EDGES[:, 0]).astype(np.int32)


def _chem_features(chem: chem_lib.Chemistry) -> jax.Array:
  """[B, 27]: one-hot potion permutation, potion signs > 0, stone signs > 0, the 12 edges."""
  edges = chem.edges[..., _EDGE_VERTEX, _EDGE_AXIS]
  binary = jnp.concatenate([chem.potion_signs > 0, chem.stone_signs > 0, edges], -1)
  perm = jax.nn.one_hot(chem.potion_perm, 3).reshape(chem.potion_perm.shape[0], 9)
  return jnp.concatenate([perm, binary.astype(jnp.float32)], -1)


def _oracle_nll(net, params, batch: data.Trajectories) -> wm.SequenceNLL:
  """`sequence_nll` with Dense(chemistry) added to every token embedding."""
  W = wm.WorldModel
  obs, rew = inference.as_obs_ids(batch.obs), inference.as_reward_ids(batch.rewards)
  x = net.apply(params["wm"], obs[:, :-1], rew[:, :-1], batch.actions, method=W.embed)
  x = x + (_chem_features(batch.chemistry) @ params["chem"])[:, None]
  e, _ = net.apply(params["wm"], x, method=W.backbone)
  return wm.nll_from_logits(net.apply(params["wm"], e, obs[:, 1:], method=W.obs_logits),
                            net.apply(params["wm"], e, method=W.reward_logits), obs[:, 1:], rew[:, 1:])


def main(argv):
  del argv
  config = _CONFIG.value
  batch_size = _BATCH.value or config.train.batch_size
  config.train.update(num_steps=_STEPS.value, decay_steps=0,
                      warmup_steps=min(config.train.warmup_steps, _STEPS.value))
  net, tx, spec = train.build(config)
  oracle = _MODE.value == "oracle_input"
  key = jax.random.key(config.train.seed)
  params = {"wm": wm.init_params(net, key)}
  if oracle:
    params["chem"] = 0.1 * jax.random.normal(jax.random.fold_in(key, 1),
                                             (_CHEM_FEATURES, net.config.embed_dim))
  opt_state = tx.init(params)
  length = C.EPISODE_LENGTH if oracle else _PREFIX.value

  def nll(params, batch):
    if oracle:
      return _oracle_nll(net, params, batch)
    return wm.sequence_nll(net, params["wm"], batch.obs, batch.rewards, batch.actions)

  def loss(params, batch):
    n = nll(params, batch)
    return losses.split_nll(n.obs, n.reward)["total"]

  @jax.jit
  def step(params, opt_state, i):
    b = data.train_batch(spec, i, batch_size)
    b = data.Trajectories(obs=b.obs[:, :length + 1], rewards=b.rewards[:, :length + 1],
                          actions=b.actions[:, :length], chemistry=b.chemistry)
    value, grads = jax.value_and_grad(loss)(params, b)
    updates, opt_state = tx.update(grads, opt_state, params)
    return jax.tree.map(jnp.add, params, updates), opt_state, value * C.EPISODE_LENGTH / length

  @jax.jit
  def validate(params, start):
    n = nll(params, data.validation_batch(spec, start, 25))
    return losses.split_nll(n.obs, n.reward), losses.split_by_trial(n.obs, n.reward)["chemistry"]

  with open(_OUTPUT.value, "a") as f:
    for i in tqdm(range(_STEPS.value), desc=_MODE.value, unit="step"):
      params, opt_state, train_loss = step(params, opt_state, i)
      if (i + 1) % _EVERY.value and i + 1 < _STEPS.value:
        continue
      parts = [validate(params, s) for s in range(0, _VAL.value - _VAL.value % 25, 25)]
      rec = {k: round(float(np.mean([p[0][k] for p in parts])), 4) for k in losses.PARTS}
      by_trial = np.mean([np.asarray(p[1]) for p in parts], 0) * C.EPISODE_LENGTH / 20
      rec = dict(step=i + 1, mode=_MODE.value, train=round(float(train_loss), 4), **rec,
                 chem_by_trial=[round(float(x), 3) for x in by_trial])
      tqdm.write(json.dumps(rec))
      f.write(json.dumps(rec) + "\n")
      f.flush()


if __name__ == "__main__":
  cli.run(main)
