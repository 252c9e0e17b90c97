"""Belief particles of the learned model: tables of drawn chemistries equal the level's, the
conditioning and the draw by hand, and in a real search every node's mask is its parent's cut by
the step into it and every leaf value the trial optimum under one of its particles."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import data
from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.agents import adapters
from mbalchemy.env import optimum
from mbalchemy.model import bayes, belief, inference, memory as M, testing
from mbalchemy.search.models import learned
from mbalchemy.search.models import learned_belief
from mbalchemy.search.models import particles as P
from mbalchemy.search.models import posterior

GAMMA = 0.99
NET = wm.WorldModel(testing.tiny_config(outcome_memory=True, copy_edit_head=True,
                                        action_features=True, value_hidden=8, belief_head=True,
                                        belief_inputs="memory", belief_frame="perceived"))
HYP = bayes.hypotheses(aenv.make_params())


def test_tables_of_drawn_chemistries_equal_the_levels():
  """`hypotheses_of` on the level's own chemistries gives the level's tables, entry by entry."""
  mine = jax.jit(bayes.hypotheses_of)(HYP.chemistry)
  for name in ("latent_of_code", "code_of_latent", "latent_of_colour", "edges"):
    np.testing.assert_array_equal(getattr(mine, name), getattr(HYP, name), err_msg=name)
  np.testing.assert_array_equal(bayes.dip_table(mine), bayes.dip_table(HYP))
  np.testing.assert_array_equal(bayes.indicator_table(mine), bayes.indicator_table(HYP))


@jax.jit
def _particles(index):
  """Particles that are the level's hypotheses `index` (through their factors, as `draw`)."""
  return P.of_factors(belief.chemistry_factors(jax.tree.map(lambda x: x[jnp.asarray(index)],
                                                            HYP.chemistry)))


def _a_dip():
  """(obs, action, next_obs, t + 1, true hypothesis) of the first dip of a validation episode
  whose stone changes."""
  spec = data.DatasetSpec()
  batch = jax.device_get(data.validation_batch(spec, 0, 1))
  true = bayes.chemistry_index(HYP, jax.tree.map(lambda x: x[0], batch.chemistry))
  for t in range(199):
    o, a, o2 = batch.obs[0, t], batch.actions[0, t], batch.obs[0, t + 1]
    is_dip = np.any(o[:15] != o2[:15])
    if is_dip and (t + 1) % 20:
      return jnp.asarray(o), a, jnp.asarray(o2), t + 1, true
  raise AssertionError("no informative dip in the episode")


def test_condition_cuts_the_mask_to_the_particles_that_explain_the_step():
  obs, action, next_obs, t, true = _a_dip()
  full = np.asarray(jax.jit(bayes.consistent, static_argnums=5)(
      bayes.dip_table(HYP), bayes.indicator_table(HYP), obs, action, next_obs, False))
  assert full[true]
  explain, other = np.flatnonzero(full), np.flatnonzero(~full)
  index = np.concatenate([[true], explain[1:20], other[:44]])[:64]
  p = _particles(index)
  mask = posterior.pack_mask(jnp.arange(64) % 3 != 1)  # A parent that holds two in three.
  condition = jax.jit(P.condition)
  got = posterior.unpack_mask(condition(p, mask, obs, action, next_obs, t))
  want = full[index] & (np.arange(64) % 3 != 1)
  np.testing.assert_array_equal(got, want)
  assert 0 < want.sum() < 64
  # No particle explains it: the parent's mask is kept.
  none = _particles(other[:32])
  parent = posterior.pack_mask(jnp.arange(32) < 20)
  np.testing.assert_array_equal(condition(none, parent, obs, action, next_obs, t), parent)


@pytest.mark.slow
def test_the_history_cut_keeps_the_particles_that_explain_every_step():
  """`condition_on_history` on a validation episode: after its 200 steps the particles left are
  those that the exact posterior keeps (the true chemistry among them, so no step falls back),
  after 30 steps it equals 30 `condition`s in a loop, and after 0 it is the mask given."""
  batch = jax.device_get(data.validation_batch(data.DatasetSpec(), 0, 1))
  obs, actions = batch.obs[0], batch.actions[0]
  true = bayes.chemistry_index(HYP, jax.tree.map(lambda x: x[0], batch.chemistry))
  _, log_post = bayes.episode_nll(HYP, obs, actions)
  index = np.concatenate([[true], np.arange(63) * 661 % HYP.size])
  p = _particles(index)
  cut = jax.jit(P.condition_on_history)
  full = P.all_mask(64)
  kept = posterior.unpack_mask(cut(p, full, jnp.asarray(obs), jnp.asarray(actions), 200))
  np.testing.assert_array_equal(kept, np.isfinite(np.asarray(log_post))[index])
  assert kept[0] and int(P.mask_count(cut(p, full, obs, actions, 200))) == int(kept.sum()) < 64
  condition, loop = jax.jit(P.condition), full
  for t in range(30):
    loop = condition(p, loop, obs[t], actions[t], obs[t + 1], t + 1)
  np.testing.assert_array_equal(cut(p, full, obs, actions, 30), loop)
  np.testing.assert_array_equal(cut(p, full, obs, actions, 0), full)
  # Batched over lengths (a while loop under vmap): each history keeps its own mask.
  lengths = jnp.asarray([0, 30, 200])
  batched = jax.jit(jax.vmap(P.condition_on_history, in_axes=(None, None, None, None, 0)))(
      p, full, obs, actions, lengths)
  for row, length in zip(np.asarray(batched), [0, 30, 200]):
    np.testing.assert_array_equal(row, cut(p, full, obs, actions, length))


@pytest.mark.slow
def test_the_learned_planner_with_history_cut_roots_its_particles_in_the_history():
  """The learned adapter with `history_cut`, fed the first 30 steps of a validation episode:
  at each step its root's mask is `condition_on_history` of the root's own particles by the
  steps before it (none cut at step 0, some later), and without the switch it is every
  particle; the switch needs particles and the other planners refuse it."""
  config = S.SearchConfig(max_depth=2, leaf_value="revealed", horizon="trial")
  cut_config = dataclasses.replace(config, history_cut=True)
  params = testing.peaked_params(NET)
  batch = jax.device_get(data.validation_batch(data.DatasetSpec(), 0, 1))
  obs, actions, rewards = batch.obs[0], batch.actions[0], batch.rewards[0]
  steps = 30
  masks = {}
  for name, c in (("cut", cut_config), ("plain", config)):
    adapter = adapters.learned_adapter(NET, c, belief_particles=64)
    observe = jax.jit(adapter.observe)
    belief = adapter.init(params, jax.random.key(0), aenv.make_params())
    masks[name] = []
    for t in range(steps):
      prev = actions[t - 1] if t else 0
      belief, root, _ = observe(params, jax.random.key(t), belief, jnp.int32(prev),
                                jnp.asarray(obs[t]), jnp.float32(rewards[t]), jnp.int32(t), None)
      want = P.condition_on_history(jax.tree.map(lambda x: x[0], root.context.particles),
                                    P.all_mask(64), jnp.asarray(obs), jnp.asarray(actions), t)
      if name == "cut":
        np.testing.assert_array_equal(root.payload.mask[0], want, err_msg=f"step {t}")
      masks[name].append(int(P.mask_count(root.payload.mask[0])))
      # The support the certain-root switch reads: the chemistries the mask keeps.
      assert int(root.support[0]) == int(P.distinct_count(
          jax.tree.map(lambda x: x[0], root.context.particles), root.payload.mask[0]))
  assert masks["plain"] == [64] * steps
  assert masks["cut"][0] == 64 and min(masks["cut"]) < 64
  with pytest.raises(ValueError, match="history_cut=True cuts the root's belief particles"):
    adapters.learned_planner(NET, cut_config, 2)
  for planner in (adapters.bayes_planner, adapters.oracle_planner):
    with pytest.raises(ValueError, match="history_cut=True cuts the learned root"):
      planner(aenv.make_params(), cut_config, 2)


def test_pick_is_uniform_over_the_set_bits():
  """3,000 picks from a mask of three particles: only those, each 1/3 (±0.03, 4 s.e.)."""
  bits = np.zeros(64, bool)
  bits[[3, 7, 40]] = True
  picks = np.asarray(jax.vmap(lambda k: P.pick(posterior.pack_mask(jnp.asarray(bits)), k))(
      jax.random.split(jax.random.key(0), 3000)))
  assert set(np.unique(picks)) == {3, 7, 40}
  np.testing.assert_allclose(np.bincount(picks, minlength=64)[[3, 7, 40]] / 3000, 1 / 3, atol=0.03)



@pytest.mark.parametrize("num,density", [(32, 1.0), (64, 0.02), (1024, 0.001), (1024, 0.4),
                                         (1024, 1.0)])
def test_pick_is_the_first_position_whose_running_count_exceeds_the_uniform(num, density):
  """`pick` reads the mask word by word; it equals the definition on the unpacked bits: with
  u = uniform(key) * count, the first position whose running count of set bits exceeds u
  (the last position if none does), for 64 masks of each size and density, and `mask_count`
  is the number of set bits."""
  rng = np.random.default_rng(num + int(1000 * density))
  bits = rng.random((64, num)) < density
  bits[np.arange(64), rng.integers(0, num, 64)] = True  # at least one set bit
  masks = jax.vmap(posterior.pack_mask)(jnp.asarray(bits))
  keys = jax.random.split(jax.random.key(num), 64)
  picks = np.asarray(jax.jit(jax.vmap(P.pick))(masks, keys))
  u = np.asarray(jax.vmap(jax.random.uniform)(jax.random.split(jax.random.key(num), 64)))
  for b in range(64):
    running = np.cumsum(bits[b])
    above = np.nonzero(running > np.float32(u[b]) * np.float32(running[-1]))[0]
    assert picks[b] == (above[0] if above.size else num - 1)
    assert bits[b, picks[b]]
  np.testing.assert_array_equal(np.asarray(jax.vmap(P.mask_count)(masks)), bits.sum(1))

def test_draws_follow_the_heads_marginals_in_the_latent_frame():
  """A head peaked on one chemistry in the perceived frame: every draw is that chemistry
  (mapped back to the latent frame); flat logits: the stone map's 8 values about equally."""
  target = jax.tree.map(lambda x: x[12_345], HYP.chemistry)
  perceived = belief.targets(target, "perceived")
  peaked = belief.Factors(*(jax.nn.one_hot(i, n) * 1e4
                            for i, n in zip(perceived, belief.FACTOR_SIZES)))
  draw = jax.jit(P.draw, static_argnums=(2, 3))
  p = draw(peaked, jax.random.key(1), 64, "perceived")
  for got, want in zip(p.factors, belief.chemistry_factors(target)):
    np.testing.assert_array_equal(got, np.full(64, int(want)))
  np.testing.assert_array_equal(p.dips, np.repeat(np.asarray(bayes.dip_table(HYP))[:, [12_345]],
                                                  64, axis=1))
  flat = belief.Factors(*(jnp.zeros(n) for n in belief.FACTOR_SIZES))
  counts = np.bincount(np.asarray(draw(flat, jax.random.key(2), 2048, "latent").factors.stone_map),
                       minlength=8)
  np.testing.assert_allclose(counts / 2048, 1 / 8, atol=0.03)


def test_the_distinct_count_of_particles_is_the_number_of_different_chemistries():
  """By hand (chemistries 5, 9, 5, 2, 9, 9: three), a peaked head's draws (one) and a flat
  head's (the count of distinct factor rows, computed apart)."""
  hand = P.of_factors(jax.tree.map(lambda x: x[jnp.array([5, 9, 5, 2, 9, 9] + [2] * 26)],
                                   belief.chemistry_factors(HYP.chemistry)))
  assert int(P.distinct_count(hand)) == 3
  # Under a mask: only the particles it keeps count (a left-out 9 merges with no kept one).
  def masked(keep):
    bits = np.zeros(32, bool)
    bits[keep] = True
    return int(P.distinct_count(hand, posterior.pack_mask(jnp.asarray(bits))))
  assert (masked([0, 2]), masked([0, 1, 4]), masked([3, 6, 7]), masked([1, 3, 5])) == (1, 2, 1, 2)
  assert masked(list(range(32))) == 3
  target = jax.tree.map(lambda x: x[777], HYP.chemistry)
  peaked = belief.Factors(*(jax.nn.one_hot(i, n) * 1e4 for i, n in
                            zip(belief.targets(target, "perceived"), belief.FACTOR_SIZES)))
  draw = jax.jit(P.draw, static_argnums=(2, 3))
  assert int(P.distinct_count(draw(peaked, jax.random.key(1), 64, "perceived"))) == 1
  flat = belief.Factors(*(jnp.zeros(n) for n in belief.FACTOR_SIZES))
  p = draw(flat, jax.random.key(2), 256, "latent")
  rows = np.stack([np.asarray(f) for f in p.factors], -1)
  assert int(P.distinct_count(p)) == len(np.unique(rows, axis=0)) > 1


@pytest.mark.slow
def test_in_the_tree_masks_follow_the_path_and_values_come_from_the_mask():
  """A real search of the tiny model with 64 particles of its (untrained, spread) belief head:
  every node's mask is `condition` of its parent's by the step into it, some masks are cut,
  and every leaf value is the trial optimum under one particle of the node's mask."""
  params = testing.peaked_params(NET)
  batch = data.validation_batch(data.DatasetSpec(), 0, 2)
  obs = np.asarray(inference.as_obs_ids(batch.obs))
  rew = np.asarray(inference.as_reward_ids(batch.rewards))
  act = np.asarray(batch.actions)
  hist = 24
  lengths = np.array([hist, hist - 3])
  _, cache = testing.fast_jit(lambda p, o, r, a: wm.prefill(NET, p, o, r, a, max_len=30))(
      params, obs[:, :hist], rew[:, :hist], act[:, :hist])
  cache = wm.KVCache(kv=cache.kv, length=jnp.asarray(lengths, jnp.int32))
  table = M.sequence_memory(jax.nn.one_hot(obs[:, :hist + 1], wm.MAX_VOCAB), act[:, :hist + 1])
  b = np.arange(2)
  root = learned.learned_root(cache, obs[b, lengths], rew[b, lengths], table[b, lengths])
  root = learned_belief.with_belief_particles(NET, params, jax.random.key(3), root, 64)
  np.testing.assert_array_equal(root.support, jax.vmap(P.distinct_count)(root.context.particles))
  model = learned.learned_model(NET, distinct_only=False, leaf_values="revealed",
                                belief_particles=64)
  config = S.SearchConfig(max_depth=4, c1=0.0, c2=1e6, leaf_value="revealed", horizon="trial")
  out = testing.fast_jit(S.search, static_argnames=("model", "config", "num_expansions"))(
      params, jax.random.key(0), root, model, config, 24)
  tree = jax.tree.map(np.asarray, out.tree)
  condition = jax.jit(P.condition)
  values_under = jax.jit(jax.vmap(
      lambda f, o, t: optimum.trial_value(belief.state_showing(belief.chemistry_of(f),
                                                               jax.random.key(0), o, t), GAMMA),
      in_axes=(0, None, None)))
  checked = cut = 0
  for bb in range(2):
    p = jax.tree.map(lambda x: x[bb], root.context.particles)
    for d in np.flatnonzero(tree.decision_parent[bb] != S.Tree.NO_PARENT):
      c = tree.decision_parent[bb, d]
      parent = tree.chance_parent[bb, c]
      t = lengths[bb] + tree.decision_depth[bb, d]
      o, o2 = (wm.decode_obs(tree.decision_payload.obs[bb, n]) for n in (parent, d))
      want = condition(p, tree.decision_payload.mask[bb, parent], o, tree.chance_action[bb, c],
                       o2, t)
      mask = tree.decision_payload.mask[bb, d]
      np.testing.assert_array_equal(mask, want)
      cut += int(not np.array_equal(mask, tree.decision_payload.mask[bb, parent]))
      if tree.decision_depth[bb, d] < 4 and (t % 20):
        held = np.asarray(posterior.unpack_mask(jnp.asarray(mask)))
        options = np.asarray(values_under(p.factors, o2, t))[held]
        assert np.min(np.abs(options - tree.decision_value[bb, d])) < 1e-4
      checked += 1
  assert checked >= 20 and cut >= 3


def test_particle_switches_refuse_what_they_cannot_price():
  plain = wm.WorldModel(testing.tiny_config(outcome_memory=True, belief_head=True, value_hidden=8))
  config = S.SearchConfig(max_depth=2, leaf_value="revealed")
  with pytest.raises(ValueError, match="belief_inputs='memory'"):
    adapters.learned_planner(plain, config, 2, belief_particles=64)
  with pytest.raises(ValueError, match="multiple of 32"):
    adapters.learned_planner(NET, config, 2, belief_particles=48)
  with pytest.raises(ValueError, match="leaf_value='revealed'"):
    adapters.learned_planner(NET, S.SearchConfig(max_depth=2, leaf_value="cash_in"), 2,
                             belief_particles=64)
  # The certain-search switch needs a support, which only the particles count.
  certain = S.SearchConfig(max_depth=2, leaf_value="revealed", max_backup_support=1)
  with pytest.raises(ValueError, match="max_backup_support=1 reads the root's support"):
    adapters.learned_planner(NET, certain, 2)
  adapters.learned_planner(NET, certain, 2, belief_particles=64)
