"""Planning agents: the learned-model planner's history cache, full episodes, the oracle planner."""

import functools

import jax
import jax.numpy as jnp
from jax.extend import core as jex_core
import numpy as np
import pytest

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.agents import adapters
from mbalchemy.env import evaluation_set
from mbalchemy.model import testing
from mbalchemy.search.models import learned
from mbalchemy.search import models as M

NET = wm.WorldModel(testing.tiny_config())
ENV = aenv.make_params(evaluation_set.LEVEL)
POLICY = adapters.learned_planner(NET, S.SearchConfig(max_depth=3), 4)
EMBED_IN = 39 * wm.MAX_VOCAB + wm.NUM_REWARDS + aenv.NUM_ACTIONS  # Token one-hot width.


def _play(policy, params, key, states, ids):
  """Whole episodes of B games, as `agents.rollout` plays them (act vmapped, t shared),
  but episode b's act key depends only on (key, t, ids[b]) and the agent states are
  returned.

  Returns (obs [B, 201, 39], rewards [B, 201] (r_0 = 0), actions [B, 200], final agent
  states).
  """
  act = jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))
  env_step = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))
  agent = jax.vmap(policy.init, in_axes=(None, 0, None))(params, jax.random.split(key, len(ids)),
                                                         ENV)
  obs = jax.vmap(aenv.observation, in_axes=(0, None))(states, ENV)

  def body(carry, t):
    states, agent, obs, reward = carry
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(key, t), i))(ids)
    action, agent = act(params, keys, agent, obs, reward, t, states, ENV)
    new_obs, states, new_reward, _, _ = env_step(None, states, action, ENV)
    return (states, agent, new_obs, new_reward), (obs, reward, action)

  init = (states, agent, obs, jnp.zeros(len(ids), jnp.float32))
  (_, agent, last_obs, last_reward), (obs, rew, act) = jax.lax.scan(
      body, init, jnp.arange(aenv.EPISODE_LENGTH))
  obs = jnp.concatenate([jnp.swapaxes(obs, 0, 1), last_obs[:, None]], axis=1)
  rew = jnp.concatenate([rew.T, last_reward[:, None]], axis=1)
  return obs, rew, act.T, agent


_play_jit = testing.fast_jit(_play, static_argnums=0)


_reset = jax.jit(jax.vmap(aenv.reset, in_axes=(0, None)), static_argnums=1)


def _states(num):
  return _reset(jax.random.split(jax.random.key(4), num), ENV)[1]


@pytest.mark.slow
def test_learned_planner_plays_episodes_on_the_real_history():
  """Two whole episodes. After the last `act` (t = 199) the agent's cache holds tokens
  0..198 = (o_i, r_i, a_i) of the real trajectory (r_0 = 0), equal to one full
  forward. Each episode plays the same whatever its batch slot, and the world-model
  params are an argument (new params: same compiled program, different play)."""
  params = testing.random_params(NET, seed=3)
  key = jax.random.key(1)
  states = _states(2)
  obs, rew, act, agent = _play_jit(POLICY, params, key, states, jnp.arange(2))
  obs, rew, act = np.asarray(obs), np.asarray(rew), np.asarray(act)
  np.testing.assert_array_equal(rew[:, 0], 0.0)
  assert ((act >= 0) & (act < aenv.NUM_ACTIONS)).all()
  trial_returns = rew[:, 1:].reshape(2, aenv.NUM_TRIALS, aenv.STEPS_PER_TRIAL).sum(-1)
  assert np.isfinite(trial_returns).all()
  assert (trial_returns >= -9).all() and (trial_returns <= 45).all()  # 3 stones of -3..15.

  last = aenv.EPISODE_LENGTH - 1
  history = agent.belief.history
  np.testing.assert_array_equal(history.length, [last, last])
  _, cache = testing.fast_jit(functools.partial(wm.prefill, NET, max_len=aenv.EPISODE_LENGTH))(
      params, obs[:, :last], rew[:, :last], act[:, :last])
  expected = learned.root_context(cache)
  for got, want in zip(history.keys + history.values, expected.keys + expected.values):
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
  np.testing.assert_array_equal(agent.belief.prev_obs, wm.encode_obs_checked(obs[:, last]))
  np.testing.assert_array_equal(agent.belief.prev_reward, wm.encode_reward_checked(rew[:, last]))
  np.testing.assert_array_equal(agent.prev_action, act[:, last])

  swapped = jax.tree.map(lambda x: x[::-1], states)
  _, _, act_swapped, agent_swapped = _play_jit(POLICY, params, key, swapped, jnp.arange(2)[::-1])
  np.testing.assert_array_equal(np.asarray(act_swapped)[::-1], act)
  for got, want in zip(agent_swapped.belief.history.keys, history.keys):
    np.testing.assert_allclose(np.asarray(got)[::-1], want, rtol=0, atol=1e-6)

  compiled = _play_jit._cache_size()  # pylint: disable=protected-access
  _, _, act_other, _ = _play_jit(POLICY, testing.random_params(NET, seed=4), key, states,
                                 jnp.arange(2))
  assert _play_jit._cache_size() == compiled  # pylint: disable=protected-access
  assert not np.array_equal(np.asarray(act_other), act)


@pytest.mark.slow
def test_one_model_call_per_expansion_for_the_batch():
  """In the vmapped act of B episodes, the expansion loop embeds ONE batch of B tokens
  per iteration (the model runs once per expansion for all B x K samples), and the
  real history grows by one batch of B tokens outside it."""
  batch = 2
  params = testing.random_params(NET)
  states = _states(batch)
  agent = jax.vmap(POLICY.init, in_axes=(None, 0, None))(
      params, jax.random.split(jax.random.key(0), batch), ENV)
  act = jax.vmap(POLICY.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))
  obs = jax.vmap(aenv.observation, in_axes=(0, None))(states, ENV)
  jaxpr = jax.make_jaxpr(lambda *a: act(*a, ENV))(
      params, jax.random.split(jax.random.key(1), batch), agent, obs, jnp.zeros(batch),
      jnp.int32(3), states)

  found = []

  def walk(jx, loops):
    for eqn in jx.eqns:
      if eqn.primitive.name == "dot_general":
        lhs, rhs = (v.aval.shape for v in eqn.invars)
        if rhs == (EMBED_IN, NET.config.d_model):
          found.append((loops, lhs))
      for value in eqn.params.values():
        for inner in value if isinstance(value, (list, tuple)) else [value]:
          if isinstance(inner, jex_core.ClosedJaxpr):
            walk(inner.jaxpr, loops + (eqn.primitive.name,))
          elif isinstance(inner, jex_core.Jaxpr):
            walk(inner, loops + (eqn.primitive.name,))

  walk(jaxpr.jaxpr, ())
  # The root-capacity switch stays a real branch (t is shared): each of its 4 branches
  # holds one search loop; had it become a select, there would be no "cond".
  expected = [((), (batch, EMBED_IN))] + [(("cond", "scan"), (batch, 1, EMBED_IN))] * 4
  assert sorted(found) == expected, found


@pytest.mark.slow
def test_root_buckets_do_not_change_play():
  """Searching on the history cut to its bucket's capacity plays exactly as searching on
  the full 200-slot context (1 bucket), episode after episode."""
  params = testing.random_params(NET, seed=5)
  one_bucket = adapters.learned_planner(NET, S.SearchConfig(max_depth=3), 4, root_buckets=1)
  states = _states(2)
  _, rew4, act4, _ = _play_jit(POLICY, params, jax.random.key(2), states, jnp.arange(2))
  _, rew1, act1, _ = _play_jit(one_bucket, params, jax.random.key(2), states, jnp.arange(2))
  np.testing.assert_array_equal(act4, act1)
  np.testing.assert_array_equal(rew4, rew1)
  assert adapters.root_capacities(4) == (50, 100, 150, 200)
  assert adapters.root_capacities(3) == (67, 134, 200)
  with pytest.raises(ValueError, match="root_buckets=0"):
    adapters.learned_planner(NET, S.SearchConfig(max_depth=3), 4, root_buckets=0)


@pytest.mark.slow
def test_oracle_planner_beats_uniform_random():
  """On the first 4 evaluation episodes, 40 expansions per step score far above
  uniform random play (measured with seed 0: planner 58.25, uniform 10.75; the
  random heuristic gets 105.75 here, see the sweep in experiments/ for larger budgets)."""
  es = evaluation_set.load(4)
  policy = adapters.oracle_planner(ENV, S.SearchConfig(), 40)
  assert policy.privileged
  res = agents.evaluate_fixed(policy, jax.random.key(0), ENV, es.chemistry, es.items)
  uniform = agents.evaluate_fixed(agents.uniform_random, jax.random.key(0), ENV, es.chemistry,
                                  es.items)
  assert np.isfinite(res.returns).all()
  assert res.returns.mean() > uniform.returns.mean() + 25.0
  assert (res.returns <= es.search_oracle.sum(-1)).all()  # The exact oracle is an upper bound.


@pytest.mark.slow
def test_bayes_planner_keeps_the_exact_posterior_of_the_real_history():
  """Two whole episodes with the Bayes-model planner (8 expansions): after the last act its
  posterior mask is the support of `bayes.episode_nll`'s posterior on the real o_0..o_199,
  it holds the true chemistry, and each episode plays the same in either batch slot."""
  from mbalchemy.model import bayes
  tables = M.bayes_params(ENV)
  policy = adapters.bayes_planner(ENV, S.SearchConfig(), 8)
  assert not policy.privileged and policy.name == "bayes_planner_8"
  states = _states(2)
  key = jax.random.key(6)
  obs, rew, act, agent = _play_jit(policy, tables, key, states, jnp.arange(2))
  obs, act = np.asarray(obs), np.asarray(act)
  last = aenv.EPISODE_LENGTH - 1
  for b in range(2):
    _, log_post = bayes.episode_nll(tables.hypotheses, obs[b, :last + 1], act[b, :last])
    np.testing.assert_array_equal(np.asarray(agent.belief.posterior[b]), np.isfinite(log_post))
    truth = bayes.chemistry_index(tables.hypotheses,
                                  jax.tree.map(lambda x: x[b], states.chemistry))
    assert bool(agent.belief.posterior[b, truth])
  np.testing.assert_array_equal(agent.belief.prev_obs, obs[:, last])
  trial_returns = np.asarray(rew)[:, 1:].reshape(2, aenv.NUM_TRIALS, aenv.STEPS_PER_TRIAL).sum(-1)
  assert (trial_returns >= -9).all() and (trial_returns <= 45).all()
  swapped = jax.tree.map(lambda x: x[::-1], states)
  _, _, act_swapped, _ = _play_jit(policy, tables, key, swapped, jnp.arange(2)[::-1])
  np.testing.assert_array_equal(np.asarray(act_swapped)[::-1], act)


def _scan_lengths_under_cond(jaxpr):
  """The lengths of the scans (fori_loops of static bounds) inside each `cond` branch."""
  found = []

  def walk(jx, in_cond):
    for eqn in jx.eqns:
      if eqn.primitive.name == "scan" and in_cond:
        found.append(eqn.params["length"])
      for value in eqn.params.values():
        for inner in value if isinstance(value, (list, tuple)) else [value]:
          inner = inner.jaxpr if isinstance(inner, jex_core.ClosedJaxpr) else inner
          if isinstance(inner, jex_core.Jaxpr):
            walk(inner, in_cond or eqn.primitive.name == "cond")

  walk(jaxpr.jaxpr, False)
  return found


def _toy_planner(config, num_expansions, support_of=None, certain_state=None):
  """`model_planner` over the tabular toy MDP (`search.testing`): every root is state 0 at the
  real step; the agent's params are the MDP's tables. `support_of(reward)`: the roots' support
  (None: not counted); `certain_state`: the adapter's (`ModelAdapter.certain_state`)."""
  from mbalchemy.agents.planner import ModelAdapter, model_planner
  from mbalchemy.search import testing as toy
  rng = np.random.default_rng(0)
  p = rng.dirichlet(np.ones(4), size=(4, 3)).astype(np.float32)
  mdp = toy.TabularMDP(jnp.asarray(p), jnp.asarray(rng.normal(size=(4, 3, 4)), jnp.float32))

  def observe(params, key, belief, prev_action, obs, reward, t, env_state):
    del params, prev_action, obs, env_state
    support = None if support_of is None else support_of(reward)[None]
    return belief, S.Root(payload=jnp.zeros(1, jnp.int32), step=jnp.full(1, t, jnp.int32),
                          context=(), support=support), key

  adapter = ModelAdapter(name="toy_planner", model=toy.toy_model(3),
                         init=lambda params, key, env_params: jnp.int32(0), observe=observe,
                         certain_state=certain_state)
  return model_planner(adapter, config, num_expansions), mdp


def test_first_trial_budget_spends_its_multiple_in_the_first_trial_only():
  """`first_trial_budget=3` at 4 expansions: at a step of trial 1 the planner plays as one of
  12 expansions, at a later step as one of 4 (the same keys); the vmapped act holds the two
  searches as the branches of a real cond (the step is shared), not a select."""
  batch = 64
  keys = jax.random.split(jax.random.key(3), batch)
  sched, mdp = _toy_planner(S.SearchConfig(first_trial_budget=3), 4)
  big, small = (_toy_planner(S.SearchConfig(), e)[0] for e in (12, 4))
  assert sched.name == "toy_planner_4_first_trial_x3"
  args = lambda policy, t: (mdp, keys, jax.vmap(policy.init, in_axes=(None, 0, None))(
      mdp, keys, None), jnp.zeros(batch), jnp.zeros(batch), jnp.int32(t), jnp.zeros(batch))
  vmapped = lambda policy: jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))
  play = {p.name: jax.jit(lambda *a, p=p: vmapped(p)(*a, None)[0]) for p in (sched, big, small)}
  actions = lambda policy, t: np.asarray(play[policy.name](*args(policy, t)))

  for t, reference in ((5, big), (19, big), (20, small), (133, small)):
    np.testing.assert_array_equal(actions(sched, t), actions(reference, t), err_msg=f"t={t}")
  assert (actions(big, 5) != actions(small, 5)).any()  # The budgets play differently here.
  jaxpr = jax.make_jaxpr(lambda *a: vmapped(sched)(*a, None))(*args(sched, 3))
  assert sorted(_scan_lengths_under_cond(jaxpr)) == [4, 12]
  with pytest.raises(ValueError, match="first_trial_budget=0"):
    S.SearchConfig(first_trial_budget=0)
  with pytest.raises(ValueError, match="reuse_subtree and search_config.first_trial_budget=3"):
    adapters.oracle_planner(ENV, S.SearchConfig(first_trial_budget=3), 4, reuse_subtree=True)
