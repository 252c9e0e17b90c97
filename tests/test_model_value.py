"""The learned value head: its targets, its error, its training, and the search's learned leaf
values on the KV-cache paths equal to the full forward."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs.world_model import get_config
from mbalchemy import data
from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy import train
from mbalchemy.agents import adapters
from mbalchemy.env import constants as C
from mbalchemy.env import optimum
from mbalchemy.model import belief, inference, memory as M, testing
from mbalchemy.search.models import learned
from mbalchemy.search import values as values_lib
from mbalchemy.train import losses
from mbalchemy.search.models import alchemy

GAMMA = 0.99
NET = wm.WorldModel(testing.tiny_config(outcome_memory=True, copy_edit_head=True,
                                        action_features=True, value_head=True, belief_head=True,
                                        value_hidden=8))
HIST, MAX_LEN = 24, 30
CONFIG = S.SearchConfig(max_depth=4, c1=0.0, c2=1e6, leaf_value="learned")
_search = testing.fast_jit(S.search, static_argnames=("model", "config", "num_expansions"))


@pytest.mark.slow
def test_value_targets_are_the_trial_value_of_each_next_state():
  """`generate(..., value_discount)` entry t is `trial_value` of the state after a_t (replayed
  with the simulator), and on a trial's last step it is the best stone cashed now."""
  spec = data.DatasetSpec()
  batch = jax.device_get(data.validation_batch(spec, 0, 2, GAMMA))
  assert batch.values.shape == (2, C.EPISODE_LENGTH)
  env = spec.env_params
  key = jax.random.fold_in(spec.split_key(data.VALIDATION), 1)
  _, state = aenv.reset(jax.random.split(key)[0], env)
  step = jax.jit(lambda s, a: aenv.step(None, s, a, env)[1])
  value = jax.jit(lambda s: optimum.trial_value(s, GAMMA))
  for t in range(45):
    state = step(state, batch.actions[1, t])
    np.testing.assert_allclose(batch.values[1, t], value(state), rtol=1e-6)
  cash = jax.vmap(jax.vmap(lambda o, s: alchemy.cash_in_value(o, s, GAMMA)))(
      jnp.asarray(batch.obs[:, 1:]), jnp.broadcast_to(jnp.arange(1, 201), (2, 200)))
  cash = np.asarray(cash)
  within = (np.arange(1, 201) % C.STEPS_PER_TRIAL) != 0
  assert np.all(batch.values[:, within] >= cash[:, within] - 1e-4)   # Cashing now is a plan.
  last = (np.arange(1, 201) % C.STEPS_PER_TRIAL) == C.STEPS_PER_TRIAL - 1
  np.testing.assert_allclose(batch.values[:, last], cash[:, last], rtol=1e-6)
  assert np.all(batch.values <= 45.0) and batch.values.max() >= 15.0


def test_value_errors_by_hand():
  values = np.zeros((2, 200), np.float32)
  targets = np.zeros((2, 200), np.float32)
  targets[0, 0] = 2.0      # Trial 0: 2^2 / (2 episodes x 19 states).
  targets[1, 19] = 4.0     # The state after step 19 opens trial 1: 4^2 / (2 x 20).
  targets[:, 199] = 100.0  # The episode's end does not count.
  mse, by_trial = losses.value_errors(jnp.asarray(values), jnp.asarray(targets))
  np.testing.assert_allclose(mse, (4.0 + 16.0) / (2 * 199), rtol=1e-6)
  np.testing.assert_allclose(by_trial[0], 4.0 / 38, rtol=1e-6)
  np.testing.assert_allclose(by_trial[1], 16.0 / 40, rtol=1e-6)
  np.testing.assert_allclose(by_trial[2:], 0.0)


def _params():
  return testing.peaked_params(NET)


@functools.lru_cache(maxsize=None)
def _setup():
  params = _params()
  batch = data.validation_batch(data.DatasetSpec(), 0, 2)
  obs = np.asarray(inference.as_obs_ids(batch.obs))
  rew = np.asarray(inference.as_reward_ids(batch.rewards))
  act = np.asarray(batch.actions)
  lengths = np.array([HIST, HIST - 3])
  _, cache = testing.fast_jit(functools.partial(wm.prefill, NET, max_len=MAX_LEN))(
      params, obs[:, :HIST], rew[:, :HIST], act[:, :HIST])
  cache = wm.KVCache(kv=cache.kv, length=jnp.asarray(lengths, jnp.int32))
  table = M.sequence_memory(jax.nn.one_hot(obs[:, :HIST + 1], wm.MAX_VOCAB), act[:, :HIST + 1])
  b = np.arange(2)
  root = learned.learned_root(cache, obs[b, lengths], rew[b, lengths], table[b, lengths])
  model = learned.learned_model(NET, distinct_only=False, leaf_values="learned")
  out = _search(params, jax.random.key(0), root, model, CONFIG, 24)
  return params, (obs, rew, act, lengths), jax.tree.map(np.asarray, out.tree)


@pytest.mark.slow
def test_learned_leaf_values_in_the_tree_equal_the_full_forward():
  """Every child's leaf value in the tree equals the value head of one causal forward over
  (root history + path + the child's observation), and is 0 at the depth limit."""
  params, (obs, rew, act, lengths), tree = _setup()
  rows = []
  for b in range(2):
    for d in np.flatnonzero(tree.decision_parent[b] != S.Tree.NO_PARENT):
      c = tree.decision_parent[b, d]
      tokens = []
      while c != S.Tree.NO_PARENT:
        p = tree.chance_parent[b, c]
        tokens.append((tree.decision_payload.obs[b, p], tree.decision_payload.reward[b, p],
                       tree.chance_action[b, c]))
        c = tree.decision_parent[b, p] if p != S.Tree.ROOT_INDEX else S.Tree.NO_PARENT
      rows.append((b, d, tokens[::-1]))
  deep = [r for r in rows if tree.decision_depth[r[0], r[1]] >= CONFIG.path_length]
  rows = [r for r in rows if tree.decision_depth[r[0], r[1]] < CONFIG.path_length]
  assert deep and len(rows) >= 10
  np.testing.assert_array_equal([tree.decision_value[b, d] for b, d, _ in deep], 0.0)
  n, full_len = len(rows), HIST + CONFIG.path_length + 1
  seq = [np.zeros((n, full_len, 39), np.int32), np.zeros((n, full_len), np.int32),
         np.zeros((n, full_len), np.int32)]
  last = np.zeros(n, np.int64)
  for i, (b, d, tokens) in enumerate(rows):
    length = lengths[b]
    for x, src in zip(seq, (obs, rew, act)):
      x[i, :length] = src[b, :length]
    for j, (o, r, a) in enumerate(tokens):
      seq[0][i, length + j], seq[1][i, length + j], seq[2][i, length + j] = o, r, a
    last[i] = length + len(tokens) - 1
    seq[0][i, last[i] + 1] = tree.decision_payload.obs[b, d]   # The child's observation.
  next_obs = np.concatenate([seq[0][:, 1:], seq[0][:, -1:]], axis=1)
  _, _, heads = testing.fast_jit(functools.partial(
      NET.apply, method=wm.WorldModel.with_values))(params, seq[0], seq[1], seq[2], next_obs)
  want = np.asarray(heads["value"])[np.arange(n), last]
  got = np.array([tree.decision_value[b, d] for b, d, _ in rows])
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  assert np.std(got) > 1e-3  # The children's values differ: the head reads the sample.


@pytest.mark.slow
def test_belief_factors_index_every_chemistry_and_states_show_their_observation():
  """`chemistry_factors` and `chemistry_of` are inverse on every hypothesis of the level (in
  the order of `bayes.hypotheses`), and `state_showing` under the true chemistry rebuilds a
  real state: the same observation and the same trial value."""
  hyp = wm.bayes.hypotheses(aenv.make_params())
  f = jax.jit(belief.chemistry_factors)(hyp.chemistry)
  sizes = belief.FACTOR_SIZES
  index = ((f.rotation * sizes[1] + f.stone_map) * sizes[2] + f.potion_map) * sizes[3] + f.graph
  np.testing.assert_array_equal(index, np.arange(len(hyp.log_prior)))
  back = jax.jit(jax.vmap(belief.chemistry_of))(f)
  for got, want in zip(jax.tree.leaves(back), jax.tree.leaves(hyp.chemistry)):
    np.testing.assert_array_equal(got, want)
  env = aenv.make_params()
  states = random_states(env)

  @jax.jit
  def rebuilt(s, key):
    shown = belief.state_showing(s.chemistry, key, aenv.observation(s, env), s.t)
    return (aenv.observation(shown, env), optimum.trial_value(shown, GAMMA),
            optimum.trial_value(s, GAMMA))

  obs, value, true_value = jax.vmap(rebuilt)(states, jax.random.split(jax.random.key(0), 64))
  np.testing.assert_array_equal(obs, jax.vmap(lambda s: aenv.observation(s, env))(states))
  np.testing.assert_allclose(value, true_value, rtol=1e-6)
  assert float(np.std(true_value)) > 1.0


def random_states(env, n=64):
  """States of uniform-random episodes at random steps (a trial's middle included)."""
  keys = jax.random.split(jax.random.key(4), n)

  def walk(key):
    k_reset, k_act, k_len = jax.random.split(key, 3)
    _, s = aenv.reset(k_reset, env)
    steps = jax.random.randint(k_len, (), 0, 60)
    actions = jax.random.randint(k_act, (60,), 0, env.num_actions)
    return jax.lax.fori_loop(0, steps, lambda i, s: aenv.step(None, s, actions[i], env)[1], s)

  return jax.jit(jax.vmap(walk))(keys)


@pytest.mark.slow
def test_belief_leaf_values_are_the_trial_optimum_under_its_draws():
  """With a belief head peaked on one chemistry, every child's revealed leaf value in the tree
  is the trial optimum of a state showing the child's observation under that chemistry."""
  params, (obs, rew, act, lengths), _ = _setup()
  target = wm.bayes.hypotheses(aenv.make_params()).chemistry
  target = jax.tree.map(lambda x: x[12_345], target)
  f = belief.chemistry_factors(target)
  p = jax.tree.map(np.array, params["params"])
  for name, index in zip(belief.FACTORS, f):
    p["belief_head"][name]["bias"][int(index)] += 1e4
  params = {"params": jax.tree.map(jnp.asarray, p)}
  cache = wm.KVCache(*_prefilled(params, obs, rew, act, lengths))
  table = M.sequence_memory(jax.nn.one_hot(obs[:, :HIST + 1], wm.MAX_VOCAB), act[:, :HIST + 1])
  b = np.arange(2)
  root = learned.learned_root(cache, obs[b, lengths], rew[b, lengths], table[b, lengths])
  out = _search(params, jax.random.key(0), root, learned.learned_model(
      NET, distinct_only=False, leaf_values="revealed"), S.SearchConfig(max_depth=4, c1=0.0, c2=1e6,
                                                   leaf_value="revealed"), 24)
  tree = jax.tree.map(np.asarray, out.tree)
  value = jax.jit(lambda o, t: optimum.trial_value(belief.state_showing(
      target, jax.random.key(0), wm.decode_obs(o), t), GAMMA))
  checked = 0
  for bb in range(2):
    for d in np.flatnonzero(tree.decision_parent[bb] != S.Tree.NO_PARENT):
      depth = tree.decision_depth[bb, d]
      want = (value(tree.decision_payload.obs[bb, d], lengths[bb] + depth)
              if depth < 4 else 0.0)
      np.testing.assert_allclose(tree.decision_value[bb, d], want, rtol=1e-5, atol=1e-5)
      checked += 1
  assert checked >= 10


def _prefilled(params, obs, rew, act, lengths):
  _, cache = testing.fast_jit(functools.partial(wm.prefill, NET, max_len=MAX_LEN))(
      params, obs[:, :HIST], rew[:, :HIST], act[:, :HIST])
  return cache.kv, jnp.asarray(lengths, jnp.int32)


def test_learned_leaf_values_need_a_value_head_and_its_discount():
  plain = wm.WorldModel(testing.tiny_config())
  with pytest.raises(ValueError, match="needs a world model with a value head"):
    adapters.learned_planner(plain, S.SearchConfig(max_depth=2, leaf_value="learned"), 2)
  with pytest.raises(ValueError, match="needs a world model with a belief head"):
    adapters.learned_planner(plain, S.SearchConfig(max_depth=2, leaf_value="revealed"), 2)
  with pytest.raises(ValueError, match="value_discount=0.99"):
    adapters.learned_planner(NET, S.SearchConfig(max_depth=2, leaf_value="learned",
                                                discount=0.9), 2)
  with pytest.raises(ValueError, match="value head"):
    learned.learned_model(plain, leaf_values="learned")
  with pytest.raises(ValueError, match="expected None, 'learned' or 'revealed'"):
    learned.learned_model(NET, leaf_values="cash_in")
  with pytest.raises(ValueError, match="needs a model whose expansions give `values`"):
    values_lib.leaf_values(jnp.int32(0), jnp.int32(0), None, jnp.zeros(3, bool), None,
                           S.SearchConfig(leaf_value="learned"), None)


def _flat(params):
  from flax import traverse_util
  return traverse_util.flatten_dict(jax.device_get(params))


@pytest.mark.slow
def test_value_head_fine_tuned_alone_on_a_trained_model(tmp_path):
  """`init_from` + `trainable="heads"`: the run starts from the source's parameters, only the
  heads move (a value head and a memory-only belief head in the perceived frame), their errors
  fall, and the run resumes like any other."""
  base = get_config("smoke")
  base.model.outcome_memory = True
  base.train.update(num_steps=2, checkpoint_every=2, log_every=1, eval_every=0)
  train.train(base, str(tmp_path / "world"), progress=False)
  _, source, _ = train.restore_params(str(tmp_path / "world"))
  c = get_config("smoke")
  c.model.update(outcome_memory=True, value_head=True, belief_head=True,
                 belief_frame="perceived", belief_inputs="memory")
  c.train.update(num_steps=6, checkpoint_every=3, log_every=1, eval_every=6, eval_episodes=10,
                 init_from=str(tmp_path / "world"), trainable="heads", learning_rate=3e-3)
  state = train.train(c, str(tmp_path / "value"), progress=False)
  got, src = _flat(state.params), _flat(source)
  for k, v in src.items():
    np.testing.assert_array_equal(got[k], v)
  new = [k for k in got if k not in src]
  assert {k[1] for k in new} == {"value_head", "belief_head"}
  records = train.read_metrics(str(tmp_path / "value"))
  for name in ("value_mse", "belief_ce"):
    errors = [r[name] for r in records if r["split"] == "train"]
    assert len(errors) == 6 and errors[-1] < errors[0], (name, errors)
  validation = [r for r in records if r["split"] == "validation"][0]
  assert len(validation["by_trial"]["value_mse"]) == 10 and validation["value_mse"] > 0
  assert len(validation["by_trial"]["belief_ce"]) == 10 and validation["belief_ce"] > 0
  # A rerun restores its own checkpoint (step 6, the trained heads), not init_from's.
  again = train.train(c, str(tmp_path / "value"), progress=False)
  assert int(again.step) == 6
  for k, v in _flat(again.params).items():
    np.testing.assert_array_equal(v, got[k])
  bad = get_config("smoke")
  bad.model.update(outcome_memory=True, value_head=True, d_model=48)
  bad.train.update(num_steps=1, init_from=str(tmp_path / "world"), trainable="heads")
  with pytest.raises(ValueError, match="init_from"):
    train.train(bad, str(tmp_path / "bad"), progress=False)


def test_committed_heads_artifact_keeps_the_icl_world_model():
  """`artifacts/cpu_world_model_icl_value` is the `cpu_icl_value` preset run: the committed
  `cpu_icl` parameters unchanged under the two trained heads."""
  import os
  from tests.conftest import ROOT
  root = os.path.join(ROOT, "artifacts")
  net, heads, step = train.restore_params(os.path.join(root, "cpu_world_model_icl_value"))
  _, base, _ = train.restore_params(os.path.join(root, "cpu_world_model_icl"))
  assert step == get_config("cpu_icl_value").train.num_steps
  assert net.config.value_head and net.config.belief_head
  got, src = _flat(heads), _flat(base)
  for k, v in src.items():
    np.testing.assert_array_equal(got[k], v)
  assert {k[1] for k in got if k not in src} == {"value_head", "belief_head"}
