"""The action-selection input switches (`mbalchemy.model.selection`)."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from mbalchemy import model as wm
from mbalchemy.env import constants as C
from mbalchemy.model import encoding as enc
from mbalchemy.model import selection
from mbalchemy.model import testing

V = enc.MAX_VOCAB


def _decode(a):
  """Hand decoding of one action: (stone or None, potion or None, kind)."""
  if a == 0:
    return None, None, 0
  s, r = divmod(a - 1, 1 + C.NUM_POTIONS)
  return (s, None, 1) if r == 0 else (s, r - 1, 2)


def test_action_slots_decode_every_action():
  stone, potion, kind = map(np.asarray, selection.action_slots(jnp.arange(C.NUM_ACTIONS)))
  for a in range(C.NUM_ACTIONS):
    s, p, k = _decode(a)
    np.testing.assert_array_equal(stone[a], np.eye(3)[s] if s is not None else np.zeros(3))
    np.testing.assert_array_equal(potion[a], np.eye(12)[p] if p is not None else np.zeros(12))
    np.testing.assert_array_equal(kind[a], np.eye(3)[k])


def _features_by_hand(ids, a):
  """One token's action features from its ids [39] by plain indexing."""
  s, p, k = _decode(int(a))
  onehot = np.eye(V)[ids]  # [39, V]
  stone = onehot[5 * s:5 * s + 5].ravel() if s is not None else np.zeros(5 * V)
  potion = onehot[15 + 2 * p:17 + 2 * p].ravel() if p is not None else np.zeros(2 * V)
  return np.concatenate([stone, potion, np.eye(3)[k]]), s


def test_action_and_transition_features_match_hand_indexing():
  rng = np.random.default_rng(0)
  ids = testing.random_obs_ids(rng, (2, 9))
  acts = rng.integers(0, C.NUM_ACTIONS, (2, 9))
  acts[0, :4] = [0, 1, 2, 39]  # no-op, cauldron, first and last dip.
  onehot = jax.nn.one_hot(jnp.asarray(ids), V)
  feats = np.asarray(selection.action_features(onehot, jnp.asarray(acts)))
  trans = np.asarray(selection.transition_features(onehot, jnp.asarray(acts)))
  assert feats.shape == (2, 9, 7 * V + 3) and trans.shape == (2, 9, 12 * V + 3)
  for b in range(2):
    np.testing.assert_array_equal(trans[b, 0], 0.0)  # No transition before token 0.
    for t in range(9):
      hand, _ = _features_by_hand(ids[b, t], acts[b, t])
      np.testing.assert_array_equal(feats[b, t], hand)
      if t:
        before, s = _features_by_hand(ids[b, t - 1], acts[b, t - 1])
        after = np.eye(V)[ids[b, t]][5 * s:5 * s + 5].ravel() if s is not None else np.zeros(5 * V)
        np.testing.assert_array_equal(trans[b, t], np.concatenate([before, after]))


@pytest.mark.parametrize("name,embed", [("action_features", "select_embed"),
                                        ("transition_features", "transition_embed")])
def test_zeroed_feature_weights_give_the_plain_model(name, embed):
  """With the switch's kernel zeroed the model is the plain one bit for bit; with it random the
  encodings move (token 0 too for the action features, from token 1 on for the transition)."""
  plain, switched = wm.WorldModel(testing.tiny_config()), wm.WorldModel(testing.tiny_config(**{name: True}))
  params = testing.random_params(switched)
  base = {"params": {k: v for k, v in params["params"].items() if k != embed}}
  zeroed = jax.tree.map(lambda a: a, params)
  zeroed["params"][embed]["kernel"] = jnp.zeros_like(params["params"][embed]["kernel"])
  obs_ids = jnp.asarray(testing.random_obs_ids(np.random.default_rng(1), (2, 6)))
  rew, act = jnp.zeros((2, 6), jnp.int32), jnp.int32([[3, 1, 4, 1, 5, 9], [2, 6, 5, 3, 5, 8]])
  encode = lambda net, p: np.asarray(net.apply(p, obs_ids, rew, act, method=wm.WorldModel.encode)[0])
  np.testing.assert_array_equal(encode(switched, zeroed), encode(plain, base))
  moved = np.abs(encode(switched, params) - encode(plain, base)).max(-1)  # [B, T]
  first = 0 if name == "action_features" else 1
  assert (moved[:, :first] == 0).all() and (moved[:, first:] > 0).all(), moved


def test_transition_features_keep_the_predictions_causal():
  """Changing (o_s, r_s, a_s) for s >= 3 keeps the logits of steps < 2 (whose targets agree)."""
  net = wm.WorldModel(testing.tiny_config(action_features=True, transition_features=True))
  params = testing.random_params(net)
  obs, rew, act = testing.random_batch(0, 1, 6)
  obs2, rew2, act2 = testing.random_batch(1, 1, 6)
  obs2[:, :3], rew2[:, :3], act2[:, :3] = obs[:, :3], rew[:, :3], act[:, :3]
  f = testing.fast_jit(lambda o, r, a: wm.sequence_nll(net, params, o, r, a).total)
  nll, nll2 = np.asarray(f(obs, rew, act)), np.asarray(f(obs2, rew2, act2))
  np.testing.assert_allclose(nll[:, :2], nll2[:, :2], rtol=0, atol=1e-5)
  assert (np.abs(nll[:, 3:] - nll2[:, 3:]) > 1e-3).all()


def test_single_token_paths_accept_action_features_and_refuse_transition_features():
  from mbalchemy.search import learned
  learned.learned_model(wm.WorldModel(testing.tiny_config(action_features=True)))
  net = wm.WorldModel(testing.tiny_config(transition_features=True))
  params = testing.random_params(net)
  ids = jnp.asarray(testing.random_obs_ids(np.random.default_rng(2), (2,)))
  zero = jnp.zeros((2,), jnp.int32)
  with pytest.raises(NotImplementedError, match="transition_features"):
    wm.append(net, params, wm.init_cache(net, 2, 8), ids, zero, zero)
  with pytest.raises(ValueError, match="transition_features"):
    learned.learned_model(net)
  with pytest.raises(ValueError, match="action_features"):
    testing.tiny_config(action_features=1)


def test_trial_clock_adds_the_embedding_of_the_step_within_the_trial():
  """trial_clock: e_t = plain e_t + Embed(t mod 20) exactly (t and t + 20 get the same vector),
  in the full forward and in single-token steps; the GRU backbone refuses it."""
  kw = dict(layer_norm="pre", positions="none")
  plain, clocked = wm.WorldModel(testing.tiny_config(**kw)), wm.WorldModel(
      testing.tiny_config(trial_clock=True, **kw))
  params = testing.random_params(clocked)
  base = {"params": {k: v for k, v in params["params"].items() if k != "clock_embed"}}
  table = np.asarray(params["params"]["clock_embed"]["embedding"])  # [20, d_model]
  assert table.shape == (C.STEPS_PER_TRIAL, 16)
  obs, rew, act = testing.random_batch(3, 2, 23)
  obs_ids, rew_ids = enc.encode_obs(jnp.asarray(obs[:, :-1]))[0], enc.encode_reward(jnp.asarray(rew[:, :-1]))[0]
  encode = lambda net, p: np.asarray(net.apply(p, obs_ids, rew_ids, act, method=wm.WorldModel.encode)[0])
  e_clock, e_plain = encode(clocked, params), encode(plain, base)
  np.testing.assert_allclose(e_clock - e_plain, np.broadcast_to(table[np.arange(23) % 20], e_plain.shape),
                             rtol=0, atol=1e-5)
  e_inc, _ = wm.prefill(clocked, params, obs[:, :-1], rew[:, :-1], act, max_len=23)

  @testing.fast_jit
  def appended(obs, rew, act):  # Single-token steps (the KV cache and the planner's path).
    def body(cache, xs):
      e, cache = wm.append(clocked, params, cache, *xs)
      return cache, e
    _, e = jax.lax.scan(body, wm.init_cache(clocked, 2, 23), (jnp.swapaxes(obs, 0, 1), rew.T, act.T))
    return jnp.swapaxes(e, 0, 1)

  np.testing.assert_allclose(appended(obs[:, :-1], rew[:, :-1], act), e_clock, rtol=0, atol=1e-5)
  np.testing.assert_allclose(e_inc, e_clock, rtol=0, atol=1e-5)
  with pytest.raises(ValueError, match="trial_clock"):
    testing.tiny_config(trial_clock=True, backbone="gru")
