"""The learned-model backend: tree KV cache == full forward, children are model samples."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.model import testing
from mbalchemy.search.models import learned
from tests.conftest import fast_compile_env

TOL = 1e-5
NET = wm.WorldModel(testing.tiny_config())
HIST, MAX_LEN = 6, 10  # History tokens of root 0 (root 1 has 2 fewer), root cache size.
SHORT = HIST - 2
# Almost no exploration bonus: the search follows positive Q greedily, so paths get deep.
CONFIG = S.SearchConfig(max_depth=5, c1=0.0, c2=1e6)
NUM_EXPANSIONS = 48
# The padded full sequence: the longest history plus a whole path.
FULL_LEN = HIST + CONFIG.path_length + 1

_search = testing.fast_jit(S.search, static_argnames=("model", "config", "num_expansions"))


def _peaked_params():
  """Random weights, with output biases that make the search interesting: the
  last two observation dimensions stay random (so samples both merge and branch)
  and rewards +1 / +15 are likely (so, with no exploration bonus, the search
  follows positive Q values deep into the tree)."""
  params = testing.random_params(NET, seed=1)
  obs_head = dict(params["params"]["obs_head"])
  bias = np.array(obs_head["linear"]["bias"])  # [39, V]
  bias[:-2, 0] += 20.0
  obs_head["linear"] = dict(obs_head["linear"], bias=jnp.asarray(bias))
  reward_head = dict(params["params"]["reward_head"])
  logits = dict(reward_head["logits"])
  logits["bias"] = logits["bias"] + jnp.asarray([0.0, 0.0, 0.0, 3.0, 1.5])
  reward_head["logits"] = logits
  return {"params": dict(params["params"], obs_head=obs_head, reward_head=reward_head)}


@functools.lru_cache(maxsize=None)
def _setup():
  """Two roots with histories of HIST and HIST - 2 tokens; one search of each.

  Root 1 uses the same prefilled cache with its length cut to HIST - 2, so its
  cache holds KVs of two real but later tokens that must be masked out.
  """
  params = _peaked_params()
  obs, rew, act = testing.random_batch(0, 2, HIST)
  prefill = testing.fast_jit(functools.partial(wm.prefill, NET, max_len=MAX_LEN))
  _, cache = prefill(params, obs[:, :HIST], rew[:, :HIST], act)
  lengths = np.array([HIST, SHORT])
  cache = wm.KVCache(kv=cache.kv, length=jnp.asarray(lengths, jnp.int32))
  b = np.arange(2)
  root = learned.learned_root(cache, obs[b, lengths], rew[b, lengths])
  model = learned.learned_model(NET, distinct_only=False)
  out = _search(params, jax.random.key(0), root, model, CONFIG, NUM_EXPANSIONS)
  history = (obs, rew, act, lengths)
  return params, history, root, jax.tree.map(np.asarray, out.tree)


def _path(tree, b, c):
  """Tokens (obs ids, reward id, action) from the root to chance node c, root first."""
  tokens = []
  while c != S.Tree.NO_PARENT:
    d = tree.chance_parent[b, c]
    tokens.append((tree.decision_payload.obs[b, d], tree.decision_payload.reward[b, d],
                   tree.chance_action[b, c]))
    c = tree.decision_parent[b, d] if d != S.Tree.ROOT_INDEX else S.Tree.NO_PARENT
  return tokens[::-1]


def _full_sequences(history, paths):
  """Padded full token sequences [N, FULL_LEN] of (root b's history + path); the
  index of each path's last token."""
  obs, rew, act, lengths = history
  obs_ids = wm.encode_obs_checked(obs)
  rew_ids = wm.encode_reward_checked(rew)
  n = len(paths)
  seq_obs = np.zeros((n, FULL_LEN, 39), np.int32)  # Filler tokens (valid ids) after the path.
  seq_rew = np.zeros((n, FULL_LEN), np.int32)
  seq_act = np.zeros((n, FULL_LEN), np.int32)
  last = np.zeros(n, np.int64)
  for i, (b, tokens) in enumerate(paths):
    length = lengths[b]
    seq_obs[i, :length], seq_rew[i, :length], seq_act[i, :length] = (
        obs_ids[b, :length], rew_ids[b, :length], act[b, :length])
    for j, (o, r, a) in enumerate(tokens):
      seq_obs[i, length + j], seq_rew[i, length + j], seq_act[i, length + j] = o, r, a
    last[i] = length + len(tokens) - 1
  return seq_obs, seq_rew, seq_act, last


_encode = testing.fast_jit(functools.partial(wm.encode, NET))


@pytest.mark.slow
def test_tree_kv_cache_equals_full_forward():
  """Every chance node's cached token KV equals the KV of the same token in one
  causal forward over (root history + the node's path), for both roots."""
  params, history, _, tree = _setup()
  paths, stored, depths = [], [], []
  for b in range(2):
    for c in np.flatnonzero(tree.chance_parent[b] != S.Tree.NO_PARENT):
      tokens = _path(tree, b, c)
      paths.append((b, tokens))
      stored.append(tree.chance_payload[b, c])
      depths.append(len(tokens) - 1)
  assert len(paths) > NUM_EXPANSIONS  # Only expansions that reached max_depth made none.
  assert max(depths) >= 3  # The test reaches deep nodes (whose ancestors are tree tokens).
  seq_obs, seq_rew, seq_act, last = _full_sequences(history, paths)
  _, kv_full = _encode(params, seq_obs, seq_rew, seq_act)
  expected = np.asarray(kv_full)[np.arange(len(paths)), last]
  np.testing.assert_allclose(np.stack(stored), expected, rtol=0, atol=TOL)


@pytest.mark.slow
def test_children_are_merged_model_samples():
  """Kept children carry valid ids and the reward of their id; weights count samples."""
  _, _, _, tree = _setup()
  valid = tree.chance_parent != S.Tree.NO_PARENT
  weights = tree.chance_weights[valid]  # [n, K]
  np.testing.assert_array_equal(weights.sum(-1), CONFIG.num_samples)
  b, c = np.nonzero(valid)
  slots = 1 + c[:, None] * CONFIG.num_samples + np.arange(CONFIG.num_samples)
  kept = weights > 0
  obs = tree.decision_payload.obs[b[:, None], slots][kept]
  reward_ids = tree.decision_payload.reward[b[:, None], slots][kept]
  wm.check_obs_ids(obs)
  wm.check_reward_ids(reward_ids)
  np.testing.assert_array_equal(tree.decision_reward[b[:, None], slots][kept],
                                wm.REWARD_VALUES[reward_ids])
  # Kept children of one chance node are distinct samples.
  for i in range(len(b)):
    rows = {(o.tobytes(), int(r)) for o, r in zip(
        tree.decision_payload.obs[b[i], slots[i]][kept[i]],
        tree.decision_payload.reward[b[i], slots[i]][kept[i]])}
    assert len(rows) == kept[i].sum()
  assert (weights.max(-1) > 1).any() and (kept.sum(-1) > 1).any()  # Merges and branches occur.


@pytest.mark.slow
def test_expand_samples_the_model_at_the_node():
  """`expand` at the deepest node == `sample_next` with the same key on the full
  forward's encoding of that token; horizon flags at the last step."""
  params, history, root, tree = _setup()
  b = 0
  c = int(np.argmax(np.where(tree.chance_parent[b] >= 0,
                             tree.decision_depth[b, tree.chance_parent[b]], -1)))
  tokens = _path(tree, b, c)
  depth = len(tokens) - 1
  d = int(tree.chance_parent[b, c])
  ancestors = [int(tree.decision_parent[b, d])]
  while len(ancestors) < depth:
    ancestors.append(int(tree.decision_parent[b, tree.chance_parent[b, ancestors[-1]]]))
  ancestors = ancestors[::-1]
  path_len = CONFIG.path_length
  anc_kv = np.zeros((path_len,) + NET.config.token_kv_shape, np.float32)
  anc_kv[:depth] = tree.chance_payload[b, ancestors]
  num_samples = 16
  key = jax.random.key(11)
  context = jax.tree.map(lambda x: x[b], root.context)
  model = learned.learned_model(NET, distinct_only=False)

  @testing.fast_jit
  def expand(params, step):
    node = S.NodeView(payload=jax.tree.map(lambda x: x[b, d], tree.decision_payload),
                      step=step, depth=jnp.int32(depth), ancestor_chance=jnp.asarray(anc_kv),
                      ancestor_mask=jnp.arange(path_len) < depth)
    return model.expand(params, key, context, node, jnp.int32(tree.chance_action[b, c]),
                        num_samples)

  out = expand(params, jnp.int32(HIST + depth))
  seq_obs, seq_rew, seq_act, last = _full_sequences(history, [(b, tokens)])
  e_full, kv_full = _encode(params, seq_obs, seq_rew, seq_act)
  np.testing.assert_allclose(out.chance_payload, kv_full[0, last[0]], rtol=0, atol=TOL)
  obs_ids, reward_ids = testing.fast_jit(
      functools.partial(wm.sample_next, NET, num_samples=num_samples))(params, key,
                                                                       e_full[0, last[0]])
  np.testing.assert_array_equal(out.child_payloads.obs, obs_ids)
  np.testing.assert_array_equal(out.child_payloads.reward, reward_ids)
  np.testing.assert_array_equal(out.rewards, wm.REWARD_VALUES[np.asarray(reward_ids)])
  assert len({o.tobytes() for o in np.asarray(obs_ids)}) > 1  # A non-degenerate draw.
  codes = np.asarray(out.merge_keys)
  same_ids = (np.asarray(obs_ids)[:, None] == np.asarray(obs_ids)[None]).all(-1)
  same_ids &= np.asarray(reward_ids)[:, None] == np.asarray(reward_ids)[None]
  np.testing.assert_array_equal((codes[:, None] == codes[None]).all(-1), same_ids)
  assert not np.asarray(out.terminal).any()
  last_step = expand(params, jnp.int32(CONFIG.episode_length - 1))
  assert np.asarray(last_step.terminal).all()


def test_merge_codes_are_injective():
  rng = np.random.default_rng(0)
  obs = testing.random_obs_ids(rng, (64,))
  rew = rng.integers(0, wm.NUM_REWARDS, 64)
  obs[1], rew[1] = obs[0], rew[0]
  codes = np.asarray(learned.merge_codes(jnp.asarray(obs), jnp.asarray(rew)))
  assert codes.shape == (64, 4)
  same = (obs[:, None] == obs[None]).all(-1) & (rew[:, None] == rew[None])
  np.testing.assert_array_equal((codes[:, None] == codes[None]).all(-1), same)
  # Changing any single id (to another valid id) changes the code.
  o = np.repeat(obs[:1], 40, axis=0)
  r = np.repeat(rew[:1], 40)
  o[np.arange(39), np.arange(39)] = (o[0] + 1) % wm.OBS_VOCAB_SIZES
  r[39] = (r[39] + 1) % wm.NUM_REWARDS
  changed = np.asarray(learned.merge_codes(jnp.asarray(o), jnp.asarray(r)))
  assert not (changed == codes[0]).all(-1).any()


@pytest.mark.slow
@pytest.mark.parametrize("layer_norm", ["post", "pre"])
def test_appended_root_context_equals_prefill(layer_norm):
  """`append_token` one token at a time (`tree_step` with no ancestor) gives the
  encodings and the KVs of `prefill`'s full forward."""
  net = wm.WorldModel(testing.tiny_config(layer_norm=layer_norm))
  params = testing.random_params(net, seed=2)
  obs, rew, act = testing.random_batch(3, 2, HIST)
  obs_ids, rew_ids = wm.encode_obs_checked(obs), wm.encode_reward_checked(rew)

  @testing.fast_jit
  def run(obs_ids, rew_ids, act):
    no_ancestor = jnp.zeros((1,) + net.config.token_kv_shape)

    def body(ctx, xs):
      e, _ = jax.vmap(lambda c, o, r, a: learned.tree_step(
          net, params, o, r, a, c, no_ancestor, jnp.zeros(1, bool), 0))(ctx, *xs)
      return jax.vmap(functools.partial(learned.append_token, net, params))(ctx, *xs), e

    init = jax.vmap(lambda _: learned.init_root_context(net, MAX_LEN))(jnp.arange(2))
    xs = (jnp.swapaxes(obs_ids, 0, 1), rew_ids.T, act.T)
    appended, e_steps = jax.lax.scan(body, init, xs)
    e_full, cache = wm.prefill(net, params, obs_ids, rew_ids, act, MAX_LEN)
    return appended, jnp.swapaxes(e_steps, 0, 1), learned.root_context(cache), e_full

  appended, e_steps, expected, e_full = run(obs_ids[:, :HIST], rew_ids[:, :HIST], act)
  np.testing.assert_allclose(e_steps, e_full, rtol=0, atol=TOL)
  np.testing.assert_array_equal(appended.length, [HIST, HIST])
  for got, want in zip(appended.keys + appended.values, expected.keys + expected.values):
    assert got.shape == (2, net.config.num_heads, MAX_LEN, net.config.head_dim)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    assert (np.asarray(got)[:, :, HIST:] == 0).all()


def test_bad_inputs_are_rejected():
  with pytest.raises(ValueError, match="backbone='gru'"):
    learned.learned_model(wm.WorldModel(testing.tiny_config(backbone="gru")))
  with pytest.raises(TypeError, match="expected a WorldModel"):
    learned.learned_model("net")
  context = jax.tree.map(lambda x: x[None], learned.init_root_context(NET, 4))
  with pytest.raises(ValueError, match=r"expected \[B\], \[B, 39\] and \[B\]"):
    learned.learned_root(context, np.zeros((2, 39), np.int32), np.zeros(2, np.int32))
  with pytest.raises(TypeError, match="expected a RootContext or a KVCache"):
    learned.learned_root((), np.zeros((1, 39), np.int32), np.zeros(1, np.int32))


_SHARDED_SEARCH = r"""
import json, sys
sys.path.insert(0, {root!r})
import numpy as np, jax
from jax.sharding import Mesh
from mbalchemy import model as wm, search as S
from mbalchemy.model import testing
from mbalchemy.search.models import learned
assert jax.device_count() == 4
net = wm.WorldModel(testing.tiny_config())
params = testing.random_params(net)
obs, rew, act = testing.random_batch(0, 8, 6)
prefill = jax.jit(lambda p, o, r, a: wm.prefill(net, p, o, r, a, max_len=12))
_, cache = prefill(params, obs[:, :5], rew[:, :5], act[:, :5])
root = learned.learned_root(cache, obs[:, 5], rew[:, 5])
cfg = S.SearchConfig(max_depth=4, episode_length=12)
model = learned.learned_model(net, 12, distinct_only=False)
mesh = Mesh(np.asarray(jax.devices()), ("data",))
static = ("model", "config", "num_expansions")
plain = jax.jit(S.search, static_argnames=static)(params, jax.random.key(5), root, model=model,
                                                  config=cfg, num_expansions=20)
sharded = jax.jit(S.sharded_search, static_argnames=static + ("mesh",))(
    params, jax.random.key(5), root, model=model, config=cfg, num_expansions=20, mesh=mesh)
print(json.dumps({{k: [np.asarray(getattr(o, k)).tolist() for o in (plain, sharded)]
                  for k in ("action", "root_visits", "root_values")}}))
"""


@pytest.mark.slow
def test_sharded_search_on_four_devices_equals_search(launch):
  """`sharded_search` over 4 fake CPU devices == `search` on one (same key)."""
  import json
  import os
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  proc = launch(["-c", _SHARDED_SEARCH.format(root=root)], env=fast_compile_env(num_devices=4))
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = json.loads(proc.stdout.strip().splitlines()[-1])
  for name, (plain, sharded) in out.items():
    np.testing.assert_allclose(plain, sharded, rtol=1e-6, err_msg=name)
  assert np.asarray(out["root_visits"][0]).sum() == 8 * 20
