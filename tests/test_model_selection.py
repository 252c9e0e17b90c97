"""The input switches: the items an action selects (`selection`), the outcome memory's token
input (`memory`), and their checks."""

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


def test_action_features_match_hand_indexing():
  rng = np.random.default_rng(0)
  ids = testing.random_obs_ids(rng, (2, 9))
  acts = rng.integers(0, C.NUM_ACTIONS, (2, 9))
  acts[0, :4] = [0, 1, 2, 39]  # no-op, cauldron, first and last dip.
  onehot = jax.nn.one_hot(jnp.asarray(ids), V)
  feats = np.asarray(selection.action_features(onehot, jnp.asarray(acts)))
  assert feats.shape == (2, 9, 7 * V + 3)
  for b in range(2):
    for t in range(9):
      hand, _ = _features_by_hand(ids[b, t], acts[b, t])
      np.testing.assert_array_equal(feats[b, t], hand)


@pytest.mark.parametrize("name,embed", [("action_features", "select_embed"),
                                        ("outcome_memory", "memory_embed")])
@pytest.mark.slow
def test_zeroed_feature_weights_give_the_plain_model(name, embed):
  """With the switch's kernel zeroed the model is the plain one bit for bit; with it random the
  encodings move (from token 0 for the action features; the memory is empty, hence zero, until
  the first existing stone is seen, which is token 0 here too)."""
  plain, switched = wm.WorldModel(testing.tiny_config()), wm.WorldModel(testing.tiny_config(**{name: True}))
  params = testing.random_params(switched)
  base = {"params": {k: v for k, v in params["params"].items() if k != embed}}
  zeroed = jax.tree.map(lambda a: a, params)
  zeroed["params"][embed]["kernel"] = jnp.zeros_like(params["params"][embed]["kernel"])
  obs_ids = jnp.asarray(testing.random_obs_ids(np.random.default_rng(1), (2, 6)))
  obs_ids = obs_ids.at[:, 0:3].set(1).at[:, 3].set(0).at[:, 4].set(0)  # stone 0 exists
  rew, act = jnp.zeros((2, 6), jnp.int32), jnp.int32([[3, 1, 4, 1, 5, 9], [2, 6, 5, 3, 5, 8]])
  encode = lambda net, p: np.asarray(net.apply(p, obs_ids, rew, act, method=wm.WorldModel.encode)[0])
  np.testing.assert_array_equal(encode(switched, zeroed), encode(plain, base))
  moved = np.abs(encode(switched, params) - encode(plain, base)).max(-1)  # [B, T]
  assert (moved > 0).all(), moved


def test_switches_are_checked_and_the_planner_accepts_them():
  from mbalchemy.search.models import learned
  learned.learned_model(wm.WorldModel(testing.tiny_config(
      action_features=True, outcome_memory=True, copy_edit_head=True)))
  with pytest.raises(ValueError, match="action_features"):
    testing.tiny_config(action_features=1)
  with pytest.raises(ValueError, match="copy_edit_head"):
    testing.tiny_config(copy_edit_head=True, obs_head="linear")
