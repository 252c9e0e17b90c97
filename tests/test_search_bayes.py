"""The exact Bayesian search model: its tables are the simulator, its samples the posterior
predictive of `mbalchemy.model.bayes`, and every tree node's particles the posterior of its path."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.env import constants as C
from mbalchemy.model import bayes
from mbalchemy.search.models import posterior as B
from mbalchemy.search import models as M

PARAMS = aenv.make_params()
_fast = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


@functools.lru_cache(maxsize=None)
def _bp():
  return B.bayes_params(PARAMS)


@functools.lru_cache(maxsize=None)
def _episodes(seed=0, num=4):
  """Uniform-random episodes: obs [n, 201, 39], actions [n, 200], true hypothesis [n]."""
  @jax.jit
  def run(key):
    k_reset, k_act = jax.random.split(key)
    obs0, state = aenv.reset(k_reset, PARAMS)
    actions = jax.random.randint(k_act, (C.EPISODE_LENGTH,), 0, C.NUM_ACTIONS)
    step = lambda s, a: aenv.step(None, s, a, PARAMS)[:2][::-1]
    obs = jax.lax.scan(step, state, actions)[1]
    return jnp.concatenate([obs0[None], obs]), actions, state.chemistry

  obs, actions, chem = jax.vmap(run)(jax.random.split(jax.random.key(seed), num))
  hyp = _bp().hypotheses
  truth = [bayes.chemistry_index(hyp, jax.tree.map(lambda x: x[i], chem)) for i in range(num)]
  return np.asarray(obs), np.asarray(actions), np.array(truth)


@_fast
def _posteriors(bp, obs, actions):
  """bool[201, H]: `update_mask` chained over one episode (row t: after o_t)."""
  def body(mask, x):
    o, a, o_next, t_next = x
    mask = B.update_mask(bp, mask, o, a, o_next, t_next)
    return mask, mask

  first = B.prior_mask(bp, obs[0])
  _, masks = jax.lax.scan(body, first, (obs[:-1], actions, obs[1:], jnp.arange(1, 201)))
  return jnp.concatenate([first[None], masks])


@pytest.mark.slow
def test_dip_table_is_the_simulator():
  """Every (hypothesis, colour, perceived stone) entry of the dip table is the stone the
  simulator shows after that dip (300 random hypotheses, all 162 dips)."""
  bp = _bp()
  hyp = bp.hypotheses
  rows = np.random.default_rng(0).choice(hyp.size, 300, replace=False)
  colour, code = np.divmod(np.arange(bayes.NUM_DIPS), 27)

  @_fast
  def simulate(h, colour, code):
    z = hyp.latent_of_code[h, code]
    chem = jax.tree.map(lambda x: x[h], hyp.chemistry)
    items = aenv.Items(stones=jnp.zeros((10, 3), jnp.int32), potions=jnp.zeros((10, 12), jnp.int32))
    state = aenv.EnvState(chemistry=chem, items=items,
                          stones=jnp.full((3,), jnp.maximum(z, 0)),
                          stone_exists=jnp.ones(3, bool), potion_exists=jnp.ones(12, bool),
                          t=jnp.int32(0))
    state = state.replace(items=items.replace(
        potions=items.potions.at[0, 0].set(hyp.latent_of_colour[h, colour])))
    obs, _, _, _, _ = aenv.step(None, state, 2, PARAMS)  # Stone 0 into potion 0.
    return jnp.where(z >= 0, bayes.stone_code(obs[:3], obs[3]), -1)

  got = np.asarray(jax.vmap(jax.vmap(simulate, (None, 0, 0)), (0, None, None))(
      jnp.asarray(rows), jnp.asarray(colour), jnp.asarray(code)))            # [300, 162]
  np.testing.assert_array_equal(np.asarray(bp.dips)[:, rows].T, got)
  assert (got >= 0).mean() == pytest.approx(8 / 27)  # Only the 8 images of vertices exist.


@pytest.mark.slow
def test_posterior_mask_is_the_bayesian_posterior():
  """`prior_mask` then `update_mask` along real episodes give exactly the support of
  `bayes.episode_nll`'s posterior, at every prefix checked, and keep the true chemistry."""
  bp = _bp()
  obs, actions, truth = _episodes()
  nll = _fast(bayes.episode_nll)
  for i in range(2):
    masks = np.asarray(_posteriors(bp, obs[i], actions[i]))
    assert masks[:, truth[i]].all()
    for t in (0, 4, 19, 20, 57, 200):
      _, log_post = nll(bp.hypotheses, obs[i, :t + 1], actions[i, :t])
      np.testing.assert_array_equal(masks[t], np.isfinite(np.asarray(log_post)), err_msg=f"t={t}")


@pytest.mark.slow
def test_state_under_shows_the_observation_and_steps_like_the_real_episode():
  """Under the true chemistry `state_under` reproduces o_t, and stepping it gives o_{t+1}
  inside a trial; under any other hypothesis of the posterior it reproduces o_t too."""
  bp = _bp()
  obs, actions, truth = _episodes()
  masks = np.asarray(_posteriors(bp, obs[0], actions[0]))
  key = jax.random.key(0)

  @_fast
  def show_and_step(h, o, t, a):
    state = B.state_under(bp, h, key, o, t)
    return aenv.observation(state, PARAMS), aenv.step(None, state, a, PARAMS)[0], state.t

  for t in (0, 3, 18, 25, 111):
    seen, nxt, st = show_and_step(truth[0], obs[0, t], t, actions[0, t])
    np.testing.assert_array_equal(seen, obs[0, t])
    assert int(st) == t
    if (t + 1) % C.STEPS_PER_TRIAL:
      np.testing.assert_array_equal(nxt, obs[0, t + 1])
    for h in np.flatnonzero(masks[t])[:20]:
      np.testing.assert_array_equal(show_and_step(h, obs[0, t], t, actions[0, t])[0], obs[0, t])


def test_particles_are_the_support_or_systematic_draws():
  """A support that fits: every hypothesis once with its prior. One that does not: N
  systematic draws, so hypothesis h appears floor or ceil of N p(h) times."""
  bp = _bp()
  obs, actions, _ = _episodes()
  masks = np.asarray(_posteriors(bp, obs[0], actions[0]))
  log_prior = np.asarray(bp.hypotheses.log_prior)
  make = _fast(B.particles, static_argnums=3)
  small = int(np.argmax(masks.sum(1) <= 256))
  p = jax.tree.map(np.asarray, make(bp, jax.random.key(0), masks[small], 256))
  support = np.flatnonzero(masks[small])
  np.testing.assert_array_equal(p.index[:support.size], support)
  np.testing.assert_allclose(p.log_weight[:support.size], log_prior[support])
  assert np.isneginf(p.log_weight[support.size:]).all()
  np.testing.assert_array_equal(p.dips, np.asarray(bp.dips)[:, p.index])
  np.testing.assert_array_equal(p.indicators, np.asarray(bp.indicators)[:, p.index])

  assert masks[0].sum() > 256
  p = jax.tree.map(np.asarray, make(bp, jax.random.key(1), masks[0], 256))
  assert masks[0][p.index].all() and (p.log_weight == 0).all()
  post = np.where(masks[0], np.exp(log_prior), 0)
  expected = 256 * post / post.sum()
  counts = np.bincount(p.index, minlength=log_prior.size)
  assert (np.abs(counts - expected) < 1 + 1e-4).all()
  with pytest.raises(ValueError, match="capacity=100"):
    B.particles(bp, jax.random.key(0), masks[0], 100)
  # The roots count the whole support, whether it fits the particles or not (what
  # `SearchConfig.max_backup_support` reads): here 1, a few, and thousands.
  one = np.zeros_like(masks[0])
  one[np.flatnonzero(masks[-1])[0]] = True
  picked = np.stack([one, masks[small], masks[0]])
  root = B.bayes_root(bp, jax.random.key(2), picked, obs[0, [0, small, 0]],
                      jnp.array([0, small, 0]), 256)
  np.testing.assert_array_equal(root.support, [1, masks[small].sum(), masks[0].sum()])


def _root_at(i, t, capacity=B.DEFAULT_CAPACITY):
  bp = _bp()
  obs, actions, _ = _episodes()
  mask = np.asarray(_posteriors(bp, obs[i], actions[i]))[t]
  root = B.bayes_root(bp, jax.random.key(5), mask[None], obs[i, t][None], jnp.array([t]), capacity)
  return mask, jax.tree.map(lambda x: x[0], root)


def _exact_predictive(mask, o, t, action):
  """{next obs bytes: probability} under the exact posterior (enumerating its support)."""
  bp = _bp()
  support = np.flatnonzero(mask)
  step = _fast(jax.vmap(lambda h: aenv.step(
      None, B.state_under(bp, h, jax.random.key(0), o, t), action, PARAMS)[0]))
  nxt = np.asarray(step(jnp.asarray(support)))
  w = np.exp(np.asarray(bp.hypotheses.log_prior)[support])
  out = {}
  for row, wi in zip(nxt, w / w.sum()):
    out[row.tobytes()] = out.get(row.tobytes(), 0.0) + wi
  return out


@functools.lru_cache(maxsize=None)
def _expand(num_samples):
  model = B.bayes_model(PARAMS, True)

  def run(bp, key, context, payload, step, action):
    node = S.NodeView(payload=payload, step=step, depth=jnp.int32(0), ancestor_chance=(),
                      ancestor_mask=jnp.zeros((1,), bool))
    return model.expand(bp, key, context, node, action, num_samples)

  return _fast(run)


@pytest.mark.slow
def test_expansion_samples_the_exact_posterior_predictive():
  """At a real history whose posterior fits in the particles, a dip with several possible
  outcomes: the particles' predictive equals the exact one (to 1e-5), the sample frequencies
  of 20,000 draws match it (|error| < 5 s.e.), and each child's particle mask is the exact
  posterior after the sampled step."""
  bp = _bp()
  obs, actions, _ = _episodes()
  masks = np.asarray(_posteriors(bp, obs[0], actions[0]))
  # The first step with 8 <= |support| <= N with a dip whose outcome is uncertain.
  sizes = masks.sum(1)
  for t in np.flatnonzero((sizes <= B.DEFAULT_CAPACITY) & (sizes >= 8)):
    o = obs[0, t]
    dips = [1 + 13 * s + 1 + p for s in np.flatnonzero(o[4:15:5] == 0)
            for p in np.flatnonzero(o[16::2] == 0)]
    exact = {}
    for action in dips[:6]:
      exact = _exact_predictive(masks[t], o, t, action)
      if len(exact) >= 2:
        break
    if len(exact) >= 2:
      break
  assert len(exact) >= 2, "no uncertain dip found"
  _, root = _root_at(0, t)
  # Exactly: the particles' probabilities, summed by the observation each one predicts.
  probs = np.asarray(B.particle_probs(root.context, root.payload.mask))
  step = _fast(jax.vmap(lambda h: aenv.step(
      None, B.state_under(bp, h, jax.random.key(0), o, t), action, PARAMS)[0]))
  predicted = np.asarray(step(root.context.index))
  by_particles = {}
  for row, p in zip(predicted, probs):
    by_particles[row.tobytes()] = by_particles.get(row.tobytes(), 0.0) + p
  by_particles = {k: v for k, v in by_particles.items() if v > 0}
  assert by_particles.keys() == exact.keys()
  for row, p in exact.items():
    assert by_particles[row] == pytest.approx(p, abs=1e-5)
  out = _expand(20000)(bp, jax.random.key(3), root.context, root.payload, jnp.int32(t), action)
  nxt = np.asarray(out.child_payloads.obs)
  for row, p in exact.items():
    freq = np.mean([r.tobytes() == row for r in nxt])
    assert abs(freq - p) < 5 * np.sqrt(p * (1 - p) / len(nxt)) + 1e-9, (freq, p)
  # Children's masks: the posterior after (o, action, sample), on the particles' hypotheses.
  child_masks = np.asarray(jax.vmap(B.unpack_mask)(out.child_payloads.mask[:50]))
  update = _fast(B.update_mask)
  index = np.asarray(root.context.index)
  filled = np.isfinite(np.asarray(root.context.log_weight))
  for k in range(50):
    full = np.asarray(update(bp, masks[t], o, action, nxt[k], t + 1))
    np.testing.assert_array_equal(child_masks[k], filled & full[index])


@pytest.mark.slow
def test_trial_start_draws_fresh_items_from_the_posterior():
  """From the last step of a trial, the next observation shows fresh items: the stone 0
  code frequencies (20,000 draws) match the exact predictive, a mixture over the posterior
  of the 8 vertices' images; potion colours are uniform."""
  bp = _bp()
  obs, actions, _ = _episodes()
  masks = np.asarray(_posteriors(bp, obs[1], actions[1]))
  t = 39
  _, root = _root_at(1, t)
  out = _expand(20000)(bp, jax.random.key(4), root.context, root.payload, jnp.int32(t), 0)
  nxt = np.asarray(out.child_payloads.obs)
  codes = np.asarray(bayes.stone_code(nxt[:, :3], nxt[:, 3]))
  hyp = bp.hypotheses
  support = np.flatnonzero(masks[t])
  w = np.exp(np.asarray(hyp.log_prior)[support])
  w /= w.sum()
  latent_codes = np.asarray(hyp.code_of_latent)[support]                     # [n, 8]
  indicator = np.asarray(bayes.indicator_index(np.asarray(C.INDICATOR_BY_VERTEX), np))
  expected = np.zeros(108)
  for wi, c in zip(w, latent_codes):
    np.add.at(expected, c + 27 * indicator, wi / 8)
  freq = np.bincount(codes, minlength=108) / len(codes)
  assert (np.abs(freq - expected) < 5 * np.sqrt(expected * (1 - expected) / len(codes)) + 1e-9).all()
  colours = np.rint((nxt[:, 15::2] + 1) * 3).astype(int)
  np.testing.assert_allclose(np.bincount(colours.ravel(), minlength=6) / colours.size, 1 / 6,
                             atol=0.01)
  assert out.terminal is not None and not np.asarray(out.terminal).any()


@functools.lru_cache(maxsize=None)
def _search_from(i, t, num_expansions=60):
  mask, root = _root_at(i, t)
  root = jax.tree.map(lambda x: x[None], root)
  run = _fast(S.search, static_argnames=("model", "config", "num_expansions"))
  out = run(_bp(), jax.random.key(i), root, B.bayes_model(PARAMS, True), S.SearchConfig(),
            num_expansions)
  return mask, root, jax.tree.map(lambda x: np.asarray(x[0]), out)


@pytest.mark.slow
def test_every_tree_node_holds_the_posterior_of_its_path():
  """For every decision node of two searches (from step 5 and from the end of trial 1): its
  particle mask is the exact posterior after the real history and the node's path."""
  bp = _bp()
  update = _fast(B.update_mask)
  checked = 0
  for i, t in ((2, 5), (3, 19)):
    mask, root, out = _search_from(i, t)
    tree = out.tree
    index = np.asarray(root.context.index[0])
    filled = np.isfinite(np.asarray(root.context.log_weight[0]))
    for node in np.flatnonzero(tree.decision_parent != S.Tree.NO_PARENT):
      path, d = [], node
      while d != S.Tree.ROOT_INDEX:
        c = tree.decision_parent[d]
        path.append((tree.chance_parent[c], tree.chance_action[c], d))
        d = tree.chance_parent[c]
      full, step = mask, t
      for parent, action, child in reversed(path):
        full = np.asarray(update(bp, full, tree.decision_payload.obs[parent], action,
                                 tree.decision_payload.obs[child], step + 1))
        step += 1
      got = np.asarray(B.unpack_mask(tree.decision_payload.mask[node]))
      np.testing.assert_array_equal(got, filled & full[index])
      assert got.any()
      checked += 1
  assert checked > 100


@pytest.mark.slow
def test_batched_search_equals_single_searches():
  """Search b of a batch of 3 gives what it gives alone with the same key."""
  bp = _bp()
  obs, actions, _ = _episodes()
  steps = [0, 7, 19]
  masks = np.stack([np.asarray(_posteriors(bp, obs[i], actions[i]))[t]
                    for i, t in enumerate(steps)])
  o = np.stack([obs[i, t] for i, t in enumerate(steps)])
  run = _fast(S.search, static_argnames=("model", "config", "num_expansions"))
  model, config = B.bayes_model(PARAMS, True), S.SearchConfig()
  root = B.bayes_root(bp, jax.random.key(0), masks, o, jnp.array(steps))
  keys = jax.random.split(jax.random.key(1), 3)
  batched = run(bp, keys, root, model, config, 30)
  for b in range(3):
    alone = run(bp, keys[b:b + 1], jax.tree.map(lambda x: x[b:b + 1], root), model, config, 30)
    np.testing.assert_array_equal(alone.root_visits[0], batched.root_visits[b])
    np.testing.assert_array_equal(alone.tree.decision_payload.mask[0],
                                  batched.tree.decision_payload.mask[b])


@pytest.mark.slow
def test_resampled_particles_approximate_the_predictive_at_the_first_step():
  """At t = 0 the posterior (thousands of chemistries) exceeds the 2,048 particles: their
  predictive of every dip of stone 0 is within 0.02 of the exact one on each outcome."""
  bp = _bp()
  obs, actions, _ = _episodes()
  masks = np.asarray(_posteriors(bp, obs[3], actions[3]))
  assert masks[0].sum() > B.DEFAULT_CAPACITY
  _, root = _root_at(3, 0)
  o = obs[3, 0]
  probs = np.asarray(B.particle_probs(root.context, root.payload.mask))
  for action in (2, 5, 9):
    exact = _exact_predictive(masks[0], o, 0, action)
    step = _fast(jax.vmap(lambda h, a=action: aenv.step(
        None, B.state_under(bp, h, jax.random.key(0), o, 0), a, PARAMS)[0]))
    predicted = np.asarray(step(root.context.index))
    for row, p in exact.items():
      approx = probs[(predicted == np.frombuffer(row, np.float32)).all(-1)].sum()
      assert abs(approx - p) < 0.02, (action, approx, p)


@pytest.mark.slow
def test_bayes_model_revealed_values_equal_the_oracles_when_the_chemistry_is_known():
  """A Bayes model whose posterior is the true chemistry alone gives, for every action, the
  oracle model's rewards and values (mid-trial, after random steps)."""
  obs, state = aenv.reset(jax.random.key(8), PARAMS)
  for a in jax.random.randint(jax.random.key(9), (6,), 0, C.NUM_ACTIONS):
    obs, state, _, _, _ = aenv.step(None, state, a, PARAMS)
  bp = _bp()
  truth = bayes.chemistry_index(bp.hypotheses, state.chemistry)
  mask = np.zeros(bp.hypotheses.size, bool)
  mask[truth] = True
  root = jax.tree.map(lambda x: x[0], B.bayes_root(bp, jax.random.key(1), mask[None], obs[None],
                                                   state.t[None]))
  node = lambda payload: S.NodeView(payload=payload, step=state.t, depth=jnp.int32(0),
                                    ancestor_chance=(), ancestor_mask=jnp.zeros((1,), bool))
  bayes_expand = _fast(jax.vmap(
      lambda a: B.bayes_model(PARAMS, True, 0.99).expand(bp, jax.random.key(2), root.context,
                                                          node(root.payload), a, 2)))
  oracle_expand = _fast(jax.vmap(
      lambda a: M.true_chemistry_model(PARAMS, True, 0.99).expand((), jax.random.key(2), (),
                                                           node(state), a, 2)))
  actions = jnp.arange(C.NUM_ACTIONS)
  got, want = bayes_expand(actions), oracle_expand(actions)
  np.testing.assert_array_equal(got.rewards, want.rewards)
  np.testing.assert_allclose(got.values, want.values, rtol=1e-6)
  np.testing.assert_array_equal(got.child_payloads.obs, want.merge_keys)
  assert np.asarray(want.values).max() > 0
