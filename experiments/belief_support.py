"""How many distinct chemistries the learned belief head's particles hold, at given steps.

    python experiments/belief_support.py --checkpoint=artifacts/cpu_world_model_icl_belief \
        --episodes=20 --particles=1024

Draws `--particles` chemistries from the head after the first t steps of validation episodes
(uniform-random histories) for each step t of `--steps`, and prints, per step, the median, min
and max of the distinct count and the share of roots whose particles are one chemistry: the
learned root's `support` (`mbalchemy.search.models.particles.distinct_count`), which
`SearchConfig.max_backup_support` reads; and the share of the particles that the history's own
evidence keeps (`particles.condition_on_history`: every dip and trial start of steps 0..t-1
explained), which the head alone does not enforce, with the distinct count among those (the
support that `SearchConfig.history_cut` leaves for `max_backup_support`); and the share of
roots whose particles hold the episode's true chemistry, among all draws and among the kept
(a root without it can only be certain of a wrong one); and how far from the exact posterior
a leaf's draw among the kept particles is (`particles.pick`: the mean total variation between
its distribution over chemistries and the level's posterior after the same steps,
`bayes.hypotheses` cut by the same rules), with each kept draw weighted alike (what the
planner does) and by the importance weights prior / q (the head's probability of the draw;
the planner's switch for them, retired on 2026-12-24, is in commit e2fc7dd).
"""

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

import cli  # one-line errors for bad input (experiments/cli.py)
from mbalchemy import data
from mbalchemy import model as wm
from mbalchemy.agents import belief_planning
from mbalchemy import env as aenv
from mbalchemy.env import constants as C
from mbalchemy.model import bayes
from mbalchemy.model import belief as belief_lib
from mbalchemy.model import inference
from mbalchemy.model import memory as M
from mbalchemy.model.world_model import WorldModel
from mbalchemy.search.models import learned_belief
from mbalchemy.search.models import particles as P
from mbalchemy.search.models import posterior
from mbalchemy.train import loop

_CHECKPOINT = flags.DEFINE_string("checkpoint", "artifacts/cpu_world_model_icl_belief",
                                  "A run directory whose model has a belief head on the memory.")
_EPISODES = flags.DEFINE_integer("episodes", 20, "Validation episodes.")
_PARTICLES = flags.DEFINE_integer("particles", 1024, "Particles per root (a multiple of 32).")
_STEPS = flags.DEFINE_list("steps", ["0", "20", "40", "60", "100", "140", "180", "199"],
                           "Steps t at which the roots are taken.")


def main(argv):
  del argv
  if _PARTICLES.value < 32 or _PARTICLES.value % 32:
    raise app.UsageError(f"--particles={_PARTICLES.value}: expected a positive multiple of 32")
  try:
    steps = [int(t) for t in _STEPS.value]
  except ValueError as e:
    raise app.UsageError(f"--steps={_STEPS.value}: expected integers ({e})") from e
  if not all(0 <= t < C.EPISODE_LENGTH for t in steps) or _EPISODES.value < 1:
    raise app.UsageError(f"--steps={_STEPS.value} --episodes={_EPISODES.value}: expected steps "
                         f"in 0..{C.EPISODE_LENGTH - 1} and at least one episode")
  net, params, _ = loop.restore_params(_CHECKPOINT.value)
  try:
    learned_belief.check_particle_head(net)
  except ValueError as e:
    raise app.UsageError(str(e)) from e
  batch = data.validation_batch(data.DatasetSpec(), 0, _EPISODES.value)
  obs = jnp.asarray(inference.as_obs_ids(batch.obs), jnp.int32)
  table = M.sequence_memory(jax.nn.one_hot(obs[:, :C.EPISODE_LENGTH], wm.MAX_VOCAB),
                            jnp.asarray(batch.actions)[:, :C.EPISODE_LENGTH])
  num = _PARTICLES.value

  level = aenv.make_params()
  hyp = bayes.hypotheses(level)
  # The level's chemistries as particles (41,856, a multiple of 32), and the index of each
  # factor tuple among them (-1 off the level's support).
  every = P.of_factors(belief_lib.chemistry_factors(hyp.chemistry))
  index_of = jnp.asarray(belief_planning.hypothesis_index_table(level))

  def leaf_draw_tv(h, mask, log_weights, exact):
    """Total variation between a leaf's draw among the kept particles (hypotheses `h`, -1 off
    the support) and `exact` [H]."""
    keep = posterior.unpack_mask(mask)
    w = jnp.where(keep, jnp.exp(log_weights - jnp.max(jnp.where(keep, log_weights, -jnp.inf))),
                  0.0)
    draw = jnp.zeros(hyp.size).at[jnp.where(h >= 0, h, hyp.size)].add(w, mode="drop")
    # A kept draw off the support (never, for the default level's head) counts as all wrong.
    off = jnp.sum(jnp.where(h >= 0, 0.0, w))
    return 0.5 * (jnp.sum(jnp.abs(draw / w.sum() - exact)) + off / w.sum())

  def count(lg, k, history, actions, truth, t):
    p = P.draw(lg, k, num, net.config.belief_frame)
    # Importance weights prior / q: q of each draw is the product of its four factors'
    # probabilities under the head, in the frame the head draws in.
    h = index_of[p.factors]
    drawn = belief_lib.in_frame(p.factors, net.config.belief_frame)
    log_q = sum(jax.nn.log_softmax(l)[i] for l, i in zip(lg, drawn))
    log_w = jnp.where(h >= 0, hyp.log_prior[jnp.maximum(h, 0)], -jnp.inf) - log_q
    mask = P.condition_on_history(p, P.all_mask(num), history, actions, t)
    is_truth = jnp.all(jnp.stack([a == b for a, b in zip(p.factors, truth)]), axis=0)  # [N]
    kept_truth = jnp.any(is_truth & posterior.unpack_mask(mask))
    # The exact posterior after steps 0..t-1: the level's prior on the chemistries that
    # explain them (inside a trial every explaining chemistry explains them equally).
    held = posterior.unpack_mask(P.condition_on_history(every, P.all_mask(hyp.size), history,
                                                        actions, t))
    exact = jax.nn.softmax(jnp.where(held, hyp.log_prior, -jnp.inf))
    return (P.distinct_count(p), P.mask_count(mask), P.distinct_count(p, mask),
            jnp.any(is_truth), kept_truth, leaf_draw_tv(h, mask, jnp.zeros(num), exact),
            leaf_draw_tv(h, mask, log_w, exact))

  count = jax.jit(jax.vmap(count, in_axes=(0, 0, 0, 0, 0, None)))
  truth = jax.vmap(belief_lib.chemistry_factors)(batch.chemistry)
  history = jnp.asarray(batch.obs, jnp.float32)
  actions = jnp.asarray(batch.actions)[:, :C.EPISODE_LENGTH]
  print(f"| step | distinct of {num}: median | min | max | roots with one | particles the "
        "history's evidence keeps: median | min | distinct among them: median | roots with one | "
        "true chemistry drawn | ... and kept | leaf draw to the posterior, TV: alike | "
        "prior / q |")
  print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
  for t in steps:
    step = jnp.full((obs.shape[0],), t, jnp.int32)
    logits = net.apply(params, None, obs[:, t], table[:, t], step, method=WorldModel.belief)
    c, kept, left, drawn, held, tv_alike, tv_weighted = count(
        logits, jax.random.split(jax.random.key(t), obs.shape[0]), history, actions, truth, t)
    c, kept, left = np.asarray(c), np.asarray(kept) / num, np.asarray(left)
    print(f"| {t} | {np.median(c):.0f} | {c.min()} | {c.max()} | {(c == 1).mean():.0%} | "
          f"{np.median(kept):.0%} | {kept.min():.0%} | {np.median(left):.0f} | "
          f"{(left == 1).mean():.0%} | {np.mean(drawn):.0%} | {np.mean(held):.0%} | "
          f"{np.mean(tv_alike):.3f} | {np.mean(tv_weighted):.3f} |")


if __name__ == "__main__":
  cli.run(main)
