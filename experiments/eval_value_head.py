"""The value and belief heads' validation errors beside their floors and history-blind baselines.

  python experiments/eval_value_head.py --checkpoint=artifacts/cpu_world_model_icl_value \
      --episodes=50 --output_dir=docs/value_head

Every row predicts the same targets: the revealed value of the state after each step of the
validation episodes (`optimum.trial_value` under the true chemistry, the value head's training
target), and is scored by the mean squared error (`train.losses.value_errors`):

* the value head of the checkpoint (`mbalchemy.model.value`);
* the belief head's estimate (`mbalchemy.model.belief`): the mean trial optimum over --draws
  chemistries drawn from it (what its revealed leaf values estimate one draw at a time);
* the floor: the exact posterior mean of that value given the history, E[trial_value | o_0..o_t+1,
  a_0..a_t], over the chemistries consistent with it (`mbalchemy.search.models.posterior` particles: the
  whole support when it holds <= --particles, else that many systematic draws);
* history-blind baselines: the mean target at each step of a trial (fitted on these episodes),
  and the cash-in value of the observation (`search.models.cash_in_value`, the leaf value the
  learned planner used before it had a head).

The belief head's cross-entropy of the true chemistry is reported beside the exact posterior's.
Writes <output_dir>/value_eval.{json,md,png}.
"""

from __future__ import annotations

import json
import os

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy import data, train
from mbalchemy.env import constants as C
from mbalchemy.env import optimum
from mbalchemy.model import belief, inference
from mbalchemy.search.models import posterior as bayes_search
from mbalchemy.train import losses
from mbalchemy.search.models import alchemy

_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Workdir of a world model with a value head.",
                                  required=True)
_EPISODES = flags.DEFINE_integer("episodes", 50, "Validation episodes (from index 0).",
                                 lower_bound=1)
_BATCH = flags.DEFINE_integer("batch", 10, "Episodes per forward pass.", lower_bound=1)
_PARTICLES = flags.DEFINE_integer("particles", 512, "Posterior particles per state for the floor "
                                  "(a multiple of 32).", lower_bound=32)
_DRAWS = flags.DEFINE_integer("draws", 32, "Belief-head draws per state for its value estimate.",
                              lower_bound=1)
_OUTPUT_DIR = flags.DEFINE_string("output_dir", None, "Where value_eval.{json,md,png} go.",
                                  required=True)


def posterior_mean_values(tables, obs, actions, discount, capacity, key, true_h):
  """Along one episode (obs [T+1, 39]): float32[T] E[trial_value(s_{t+1}) | history to o_{t+1}]
  and float32[T] -log p(true chemistry | the same history), the exact posterior's cross-entropy."""
  def masks_body(mask, xs):
    o, a, o_next, t_next = xs
    mask = bayes_search.update_mask(tables, mask, o, a, o_next, t_next)
    return mask, mask

  steps = jnp.arange(1, obs.shape[0])
  first = bayes_search.prior_mask(tables, obs[0])
  _, masks = jax.lax.scan(masks_body, first, (obs[:-1], actions, obs[1:], steps))

  def mean_value(mask, o, t, k):
    k_draw, k_items = jax.random.split(k)
    parts = bayes_search.particles(tables, k_draw, mask, capacity)
    values = jax.vmap(lambda h, kk: optimum.trial_value(
        bayes_search.state_under(tables, h, kk, o, t), discount))(
            parts.index, jax.random.split(k_items, capacity))
    return jnp.sum(jax.nn.softmax(parts.log_weight) * values)

  log_prior = tables.hypotheses.log_prior
  ce = jax.vmap(lambda m: jax.nn.logsumexp(jnp.where(m, log_prior, -jnp.inf)))(masks) \
      - log_prior[true_h]
  return jax.lax.map(lambda xs: mean_value(*xs),
                     (masks, obs[1:], steps, jax.random.split(key, steps.shape[0]))), ce


def belief_mean_values(logits, obs, discount, draws, key, frame="latent"):
  """float32[T]: the mean over `draws` chemistries from the belief head's factored posterior of
  the trial optimum of s_{t+1} (what its revealed leaf values estimate), along one episode."""
  def one(lg, o, t, k):
    keys = jax.random.split(k, 2 * draws)
    chem = jax.vmap(lambda kk: belief.draw(lg, kk, frame))(keys[:draws])
    return jnp.mean(jax.vmap(lambda c, kk: optimum.trial_value(
        belief.state_showing(c, kk, o, t), discount))(chem, keys[draws:]))

  steps = jnp.arange(1, obs.shape[0])
  return jax.lax.map(lambda xs: one(*xs), (logits, obs[1:], steps,
                                           jax.random.split(key, steps.shape[0])))


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _PARTICLES.value % 32:
    raise app.UsageError(f"--particles={_PARTICLES.value} must be a multiple of 32")
  if _EPISODES.value % min(_BATCH.value, _EPISODES.value):
    raise app.UsageError(f"--episodes={_EPISODES.value} must be a multiple of --batch={_BATCH.value}")
  train.quiet_checkpoint_logs()
  net, params, step = train.restore_params(_CHECKPOINT.value)
  if not (net.config.value_head or net.config.belief_head):
    raise app.UsageError(f"--checkpoint={_CHECKPOINT.value}: its model has neither a value nor "
                         "a belief head (ModelConfig.value_head / belief_head)")
  gamma = net.config.value_discount
  spec = data.DatasetSpec()
  tables = bayes_search.bayes_params(spec.env_params)
  heads = jax.jit(lambda p, b: inference.sequence_nll_and_values(
      net, p, b.obs, b.rewards, b.actions)[1])
  floor = jax.jit(jax.vmap(lambda o, a, k, h: posterior_mean_values(
      tables, o, a, gamma, _PARTICLES.value, k, h)))
  frame = net.config.belief_frame
  belief_values = jax.jit(jax.vmap(lambda lg, o, k: belief_mean_values(
      lg, o, gamma, _DRAWS.value, k, frame)))
  sizes = belief.FACTOR_SIZES
  cash = jax.jit(jax.vmap(jax.vmap(lambda o, t: alchemy.cash_in_value(o, t, gamma))))
  batch = min(_BATCH.value, _EPISODES.value)
  rows = {k: [] for k in ("targets", "head", "belief", "floor", "cash_in")}
  ces = {"belief": [], "floor": []}
  for start in range(0, _EPISODES.value, batch):
    b = data.validation_batch(spec, start, batch, gamma)
    rows["targets"].append(np.asarray(b.values))
    out = heads(params, b)
    if "value" in out:
      rows["head"].append(np.asarray(out["value"]))
    f = belief.chemistry_factors(b.chemistry)
    true_h = ((f.rotation * sizes[1] + f.stone_map) * sizes[2] + f.potion_map) * sizes[3] + f.graph
    values, ce = floor(b.obs, b.actions, jax.random.split(jax.random.key(start), batch), true_h)
    rows["floor"].append(np.asarray(values))
    ces["floor"].append(np.asarray(ce))
    if "belief" in out:
      rows["belief"].append(np.asarray(belief_values(out["belief"], b.obs, jax.random.split(
          jax.random.key(start + 1), batch))))
      target = jax.tree.map(lambda x: jnp.broadcast_to(x[:, None], ce.shape),
                            belief.in_frame(f, frame))
      ces["belief"].append(np.asarray(belief.cross_entropy(out["belief"], target)))
    rows["cash_in"].append(np.asarray(cash(b.obs[:, 1:], jnp.broadcast_to(
        jnp.arange(1, C.EPISODE_LENGTH + 1), (batch, C.EPISODE_LENGTH)))))
    print(f"episodes {start + batch} / {_EPISODES.value}", flush=True)
  rows = {k: np.concatenate(v) for k, v in rows.items() if v}
  ces = {k: np.concatenate(v) for k, v in ces.items() if v}
  targets = rows.pop("targets")
  by_step = np.arange(1, C.EPISODE_LENGTH + 1) % C.STEPS_PER_TRIAL
  step_mean = np.array([targets[:, by_step == s].mean() for s in range(C.STEPS_PER_TRIAL)])
  rows["step_mean"] = np.broadcast_to(step_mean[by_step], targets.shape)
  labels = {"head": f"value head ({os.path.basename(os.path.normpath(_CHECKPOINT.value))}, "
                    f"step {step})",
            "belief": f"belief head: mean trial optimum over {_DRAWS.value} draws",
            "floor": f"exact posterior mean (floor; {_PARTICLES.value} particles)",
            "step_mean": "history-blind: mean target per step of the trial",
            "cash_in": "history-blind: cash-in value of the observation"}
  result = {"episodes": _EPISODES.value, "discount": gamma, "checkpoint": _CHECKPOINT.value,
            "step": step, "target_mean": float(targets[:, losses.value_mask()].mean()),
            "rows": {}}
  for name, pred in rows.items():
    mse, by_trial = losses.value_errors(jnp.asarray(pred), jnp.asarray(targets))
    result["rows"][name] = {"label": labels[name], "mse": float(mse),
                            "by_trial": np.asarray(by_trial).round(4).tolist()}
  result["cross_entropy"] = {}
  for name, ce in ces.items():
    mean, by_trial = losses._masked_mean(jnp.asarray(ce))
    result["cross_entropy"][name] = {
        "label": {"belief": "belief head (factored)", "floor": "exact posterior"}[name],
        "nats": float(mean), "by_trial": np.asarray(by_trial).round(4).tolist()}
  os.makedirs(_OUTPUT_DIR.value, exist_ok=True)
  with open(os.path.join(_OUTPUT_DIR.value, "value_eval.json"), "w") as f:
    json.dump(result, f, indent=1)
  lines = [f"Value error (MSE, return units squared) on {_EPISODES.value} validation episodes, "
           f"gamma {gamma}; mean target {result['target_mean']:.2f}.", "",
           "| predictor | all | " + " | ".join(f"trial {i + 1}" for i in range(C.NUM_TRIALS)) + " |",
           "|---|---:|" + "---:|" * C.NUM_TRIALS]
  for r in result["rows"].values():
    lines.append(f"| {r['label']} | {r['mse']:.2f} | " +
                 " | ".join(f"{v:.2f}" for v in r["by_trial"]) + " |")
  lines += ["", "Cross-entropy of the true chemistry (nats) after each state's observation:", "",
            "| posterior | all | " + " | ".join(f"trial {i + 1}" for i in range(C.NUM_TRIALS))
            + " |", "|---|---:|" + "---:|" * C.NUM_TRIALS]
  for r in result["cross_entropy"].values():
    lines.append(f"| {r['label']} | {r['nats']:.3f} | " +
                 " | ".join(f"{v:.3f}" for v in r["by_trial"]) + " |")
  table = "\n".join(lines) + "\n"
  with open(os.path.join(_OUTPUT_DIR.value, "value_eval.md"), "w") as f:
    f.write(table)
  _plot(result, os.path.join(_OUTPUT_DIR.value, "value_eval.png"))
  print(table)


def _plot(result, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(7, 4))
  trials = np.arange(1, C.NUM_TRIALS + 1)
  for r in result["rows"].values():
    ax.plot(trials, r["by_trial"], marker="o", label=f"{r['label']} ({r['mse']:.1f})")
  ax.set(xlabel="trial", ylabel="MSE of the revealed trial value", yscale="log",
         title=f"Value head against its floor ({result['episodes']} validation episodes)")
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


if __name__ == "__main__":
  cli.run(main)
