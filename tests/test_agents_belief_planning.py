"""The learned belief in the exact model's tree (`mbalchemy.agents.belief_planning`): the root it
builds from a learned root by hand; given the Bayes model's particles it is the Bayes model's
root and searches as it does; the planner plays whole episodes and refuses what it
cannot take as a posterior."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import data
from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.agents import belief_planning as BP
from mbalchemy.agents.rollout import rollout
from mbalchemy.model import belief, testing
from mbalchemy.search.models import particles as P
from mbalchemy.search.models import posterior

LEVEL = aenv.make_params()
TABLES = posterior.bayes_params(LEVEL)
INDEX_OF = BP.hypothesis_index_table(LEVEL)
NET = wm.WorldModel(testing.tiny_config(outcome_memory=True, copy_edit_head=True,
                                        action_features=True, value_hidden=8, belief_head=True,
                                        belief_inputs="memory", belief_frame="perceived"))


def _particles(index, rotation=None):
  """Learned-root particles that are the level's hypotheses `index`."""
  factors = jax.tree.map(lambda x: x[jnp.asarray(index)],
                         belief.chemistry_factors(TABLES.hypotheses.chemistry))
  if rotation is not None:
    factors = factors._replace(rotation=jnp.asarray(rotation, jnp.int32))
  return P.of_factors(factors)


def _root(particles, kept, obs, t):
  return BP.exact_root(TABLES, INDEX_OF, particles, posterior.pack_mask(jnp.asarray(kept)),
                       jnp.ones((1,), jnp.int32), obs, jnp.int32(t))


def test_the_hypothesis_table_inverts_the_levels_factors():
  factors = belief.chemistry_factors(TABLES.hypotheses.chemistry)
  np.testing.assert_array_equal(INDEX_OF[tuple(np.asarray(f) for f in factors)],
                                np.arange(TABLES.hypotheses.size))
  assert (INDEX_OF >= 0).sum() == TABLES.hypotheses.size == 41_856
  assert (INDEX_OF[1:] == -1).all()  # The default level has no rotations.


def test_the_exact_root_holds_the_kept_particles_by_hand():
  """64 particles, 5 kept (one of them off the level's support: rotation 1): four slots with
  their hypotheses, weight 1 each and their table columns; with every kept one off the
  support, the drawn ones on it."""
  index = (np.arange(64) * 653) % 41_856
  kept = np.zeros(64, bool)
  kept[[2, 9, 10, 33, 60]] = True
  rotation = np.where(np.arange(64) == 33, 1, 0)
  obs = jnp.asarray(np.linspace(-1, 1, 39), jnp.float32)
  got = _root(_particles(index, rotation), kept, obs, 7)
  use = kept & (rotation == 0)
  index = np.where(rotation == 0, index, 0)  # An off-support draw's slot: empty, at 0.
  np.testing.assert_array_equal(got.context.index[0], index)
  np.testing.assert_array_equal(got.context.log_weight[0], np.where(use, 0.0, -np.inf))
  np.testing.assert_array_equal(posterior.unpack_mask(got.payload.mask[0]), use)
  np.testing.assert_array_equal(got.context.dips[0], np.asarray(TABLES.dips)[:, index])
  np.testing.assert_array_equal(got.context.indicators[0], np.asarray(TABLES.indicators)[:, index])
  np.testing.assert_array_equal(got.payload.obs[0], obs)
  assert int(got.step[0]) == 7
  got = _root(_particles(index, rotation), np.arange(64) == 33, obs, 7)
  np.testing.assert_array_equal(posterior.unpack_mask(got.payload.mask[0]), rotation == 0)


@pytest.mark.slow
def test_with_the_bayes_models_particles_it_is_the_bayes_root_and_search():
  """The Bayes model's particles of a real posterior too large for 32 slots (3 steps of a
  validation episode: 32 systematic draws, each weight 1), handed over as a learned root's
  particles, all kept: the exact root equals `bayes_root` slot by slot, and a search from each
  plays the same tree."""
  batch = jax.device_get(data.validation_batch(data.DatasetSpec(), 0, 1))
  obs, actions = batch.obs[0], batch.actions[0]
  mask = posterior.prior_mask(TABLES, jnp.asarray(obs[0]))
  for t in range(3):
    mask = posterior.update_mask(TABLES, mask, jnp.asarray(obs[t]), actions[t],
                                 jnp.asarray(obs[t + 1]), t + 1)
  assert int(mask.sum()) > 32
  want = posterior.bayes_root(TABLES, jax.random.key(0), mask[None], obs[3][None],
                              jnp.array([3]), 32)
  ctx = jax.tree.map(lambda x: x[0], want.context)
  assert np.all(np.asarray(ctx.log_weight) == 0.0)
  got = _root(_particles(np.asarray(ctx.index)), np.ones(32, bool), obs[3], 3)
  for a, b in zip(jax.tree.leaves((got.payload, got.context, got.step)),
                  jax.tree.leaves((want.payload, want.context, want.step))):
    np.testing.assert_array_equal(a, b)
  model = posterior.bayes_model(LEVEL, True, 0.99)
  config = S.SearchConfig(horizon="trial", leaf_value="revealed", temperature=0.0)
  run = testing.fast_jit(S.search, static_argnames=("model", "config", "num_expansions"))
  a = run(TABLES, jax.random.key(5), got, model, config, 40)
  b = run(TABLES, jax.random.key(5), want._replace(support=got.support), model, config, 40)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_the_belief_planner_plays_episodes_and_refuses_uncut_particles():
  """The tiny model's belief in the exact model's tree, with the certain root's plan: two whole
  episodes, each trial's return within a trial's bounds; the planner refuses particles the
  history does not cut and a run without particles."""
  config = S.SearchConfig(horizon="trial", leaf_value="revealed", temperature=0.0,
                          history_cut=True, certain_plan=True)
  policy = BP.belief_planner(NET, LEVEL, config, 6, belief_particles=64)
  assert policy.name == "belief_planner_6"
  params = BP.planner_params(testing.peaked_params(NET), LEVEL)
  states = jax.vmap(lambda k: aenv.reset(k, LEVEL)[1])(jax.random.split(jax.random.key(2), 2))
  res = rollout(policy, jax.random.key(0), states, LEVEL, params)
  trial_returns = np.asarray(res.trial_returns)
  assert trial_returns.shape == (2, 10)
  assert (trial_returns >= -9).all() and (trial_returns <= 45).all()
  with pytest.raises(ValueError, match="history_cut=False"):
    BP.belief_planner(NET, LEVEL, dataclasses.replace(config, history_cut=False), 6)
  with pytest.raises(ValueError, match="belief_particles=0"):
    BP.belief_planner(NET, LEVEL, config, 6, belief_particles=0)
