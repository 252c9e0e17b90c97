"""The invariants of spec §12, on uniform-random rollouts (fixed seeds)."""

import functools

import jax
import numpy as np
import pytest
from scipy import stats

from mbalchemy import env as aenv
from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import constants as C
from tests.conftest import L_EVAL, L_ROT, load_fixture, random_history

NUM_EPISODES = 300


@functools.lru_cache(maxsize=None)
def history(level):
  return random_history(level, NUM_EPISODES, seed=1 if level == L_EVAL else 2)


def decode(action):
  a = np.asarray(action) - 1
  return a < 0, np.clip(a // 13, 0, 2), a % 13  # noop, stone, q (0 = cauldron, else potion q-1)


@pytest.mark.slow
@pytest.mark.parametrize("level", [L_EVAL, L_ROT])
def test_episode_structure_and_trial_starts(level):
  states, obs, actions, rewards, dones, infos = history(level)
  # §12.1: exactly 200 steps, LAST (done, discount 0) only at step 200.
  assert dones.shape == (200, NUM_EPISODES)
  np.testing.assert_array_equal(dones, np.broadcast_to((np.arange(1, 201) == 200)[:, None], dones.shape))
  np.testing.assert_array_equal(infos["discount"], 1.0 - dones)
  # §12.2: fresh items exactly at steps 20, 40, ..., 180 (and at reset), never at 200.
  expected_new = (np.arange(1, 201) % 20 == 0) & (np.arange(1, 201) < 200)
  np.testing.assert_array_equal(infos["new_trial"], np.broadcast_to(expected_new[:, None], dones.shape))
  starts = np.concatenate([[0], np.flatnonzero(expected_new) + 1])
  for j, t in enumerate(starts):
    # §12.3: 3 existing stones and 12 existing potions, equal to that trial's items.
    assert (obs[t][:, [4, 9, 14]] == 0).all() and (obs[t][:, 16::2] == 0).all()
    np.testing.assert_array_equal(states.stones[t], states.items.stones[t][:, j])
  # The LAST observation shows trial 10's final state (used potions stay used).
  np.testing.assert_array_equal(obs[200][:, 16::2] == 1, ~states.potion_exists[200])
  assert (~states.potion_exists[200]).any(axis=1).mean() > 0.9


@pytest.mark.parametrize("level", [L_EVAL, L_ROT])
def test_rewards_and_dynamics(level):
  states, obs, actions, rewards, dones, infos = history(level)
  noop, s, q = decode(actions)
  b = np.arange(NUM_EPISODES)
  before = jax.tree.map(lambda x: x[:-1], states)
  stone_ok = ~noop & np.take_along_axis(before.stone_exists, s[..., None], -1)[..., 0]
  potion_slot = np.clip(q - 1, 0, 11)
  potion_ok = np.take_along_axis(before.potion_exists, potion_slot[..., None], -1)[..., 0]
  cauldron = stone_ok & (q == 0)
  dip = stone_ok & (q > 0) & potion_ok
  z = np.take_along_axis(before.stones, s[..., None], -1)[..., 0]
  # §12.4: reward only on valid cauldron actions, equal to R(z) = 3 indicator (+12 at indicator 1).
  assert (rewards[~cauldron] == 0).all()
  np.testing.assert_array_equal(rewards[cauldron], C.VERTEX_REWARD[z[cauldron]])
  indicator = np.take_along_axis(obs[:-1].reshape(200, NUM_EPISODES, -1), (5 * s + 3)[..., None], -1)[..., 0]
  np.testing.assert_allclose(rewards[cauldron], 3 * indicator[cauldron] + 12 * (indicator[cauldron] > 0.99),
                             atol=1e-5)
  # §12.5: a dip always uses its potion, flips at most one latent coordinate k, only from -delta
  # to delta, only along an edge of the graph.
  after = jax.tree.map(lambda x: x[1:], states)
  in_trial = ~infos["new_trial"]
  used_after = ~np.take_along_axis(after.potion_exists, potion_slot[..., None], -1)[..., 0]
  assert used_after[dip & in_trial].all()
  z_new = np.take_along_axis(after.stones, s[..., None], -1)[..., 0]
  trial = np.minimum(np.arange(200) // 20, 9)[:, None]
  latent = before.items.potions[np.arange(200)[:, None], b[None], trial, potion_slot]
  k, delta_bit = latent // 2, latent % 2
  edges = before.chemistry.edges  # [200, B, 8, 3]
  has_edge = np.take_along_axis(edges.reshape(200, NUM_EPISODES, 24), (3 * z + k)[..., None], -1)[..., 0]
  should_move = dip & (((z >> k) & 1) != delta_bit) & has_edge
  m = in_trial
  np.testing.assert_array_equal(z_new[m], np.where(should_move, z ^ (1 << k), z)[m])
  changed = z_new != z
  assert not (changed & ~dip & m).any()
  frac = changed[dip & m].mean()
  # Spec §5: 0.385-0.387 under the uniform random policy; ~12k dips here, s.e. ~0.0045.
  assert abs(frac - 0.386) < 0.02, frac
  # §12.8: invalid actions and no-ops leave the observation unchanged (inside a trial).
  inert = ~cauldron & ~dip & m
  np.testing.assert_array_equal(obs[1:][inert], obs[:-1][inert])
  assert (rewards[inert] == 0).all()


@pytest.mark.parametrize("level", [L_EVAL, L_ROT])
def test_colours_act_consistently(level):
  """§12.5–7 in perceptual terms: each colour has one (k, delta) per episode; paired colours
  share k with opposite delta; a colour never moves a stone it already moved."""
  states, obs, *_ = history(level)
  colour_of = jax.vmap(aenv.colour_of_latent_potion)(jax.tree.map(lambda x: x[0], states.chemistry))
  colour_of = np.asarray(colour_of)  # [B, 6]: latent -> colour
  for i in range(NUM_EPISODES):
    assert sorted(colour_of[i].tolist()) == list(range(6))  # a bijection
    latent_of_colour = np.argsort(colour_of[i])
    k, delta = latent_of_colour // 2, latent_of_colour % 2
    pair = np.arange(6) ^ 1
    np.testing.assert_array_equal(k, k[pair])
    np.testing.assert_array_equal(delta, 1 - delta[pair])
  # The observed colour of every existing potion equals colour_of[latent] / 3 - 1.
  pot_obs = obs[:, :, 15::2]
  exists = obs[:, :, 16::2] == 0
  t_idx = np.arange(201)[:, None, None]
  latent = states.items.potions[t_idx, np.arange(NUM_EPISODES)[None, :, None],
                                np.minimum(states.t // 20, 9)[..., None], np.arange(12)[None, None]]
  expected = colour_of[np.arange(NUM_EPISODES)[None, :, None], latent] / 3.0 - 1.0
  np.testing.assert_allclose(pot_obs[exists], expected[exists], atol=1e-6)
  np.testing.assert_array_equal(pot_obs[~exists], 1.0)


@pytest.mark.parametrize("level", [L_EVAL, L_ROT])
def test_observation_consistency_and_value_sets(level):
  states, obs, *_ = history(level)
  chem = jax.tree.map(lambda x: x[0], states.chemistry)
  stones = obs[..., :15].reshape(201, NUM_EPISODES, 3, 5)
  exists = stones[..., 4] == 0
  f = stones[..., :3]
  m = chem_lib.ROTATIONS[chem.rotation]  # [B, 3, 3]
  a = np.einsum("bij,tbsj->tbsi", m, f)
  # §12.12: M f has entries +-1; s * (M f) = z; indicator = sum(z) / 3.
  assert np.isin(a[exists], (-1.0, 1.0)).all()
  z = chem.stone_signs[None, :, None, :] * a
  z_true = C.VERTEX_COORDS[states.stones]
  np.testing.assert_array_equal(z[exists], z_true[exists])
  np.testing.assert_allclose(stones[..., 3][exists], z_true.sum(-1)[exists] / 3.0, atol=1e-6)
  np.testing.assert_array_equal(stones[~exists], np.broadcast_to([2, 2, 2, 2, 1], stones[~exists].shape))
  # §12.10: a perceived 0 only in rotated chemistries, then in exactly one of the two mixed axes.
  zero = (f == 0) & exists[..., None]
  rot = np.broadcast_to(chem.rotation[None, :, None], exists.shape)
  assert not zero[rot == 0].any()
  mixed = {1: (0, 1), 2: (0, 2), 3: (1, 2)}
  for r, axes in mixed.items():
    sel = (rot == r) & exists
    assert (zero[sel][:, list(axes)].sum(-1) == 1).all()
    assert not zero[sel][:, 3 - sum(axes)].any()
  # §12.11: value sets equal the measured sets.
  ref = load_fixture("obs_value_sets.json")["levels"][level]
  for d in range(39):
    np.testing.assert_allclose(np.unique(obs[..., d]), ref[str(d)], atol=1e-5, err_msg=f"dim {d}")
    np.testing.assert_allclose(aenv.obs_value_sets(level == L_ROT)[d], ref[str(d)], atol=1e-5)


@pytest.mark.slow
def test_graph_prior_chi_square():
  """§12.9: 10^4 sampled graphs are valid, constraint-shaped and follow the §3.3 prior."""
  params = aenv.make_params(L_ROT)
  chems = jax.jit(jax.vmap(aenv.sample_chemistry, in_axes=(0, None)), static_argnums=1)(
      jax.random.split(jax.random.key(3), 10_000), params)
  edges = np.asarray(chems.edges)
  np.testing.assert_array_equal(edges, edges[:, np.arange(8)[:, None] ^ (1 << np.arange(3))[None], np.arange(3)])
  index = np.array([aenv.graph_index(e) for e in edges])  # raises if any graph is invalid
  counts = np.bincount(index, minlength=len(aenv.GRAPHS))
  chi2 = stats.chisquare(counts, aenv.GRAPH_PRIOR * len(index))
  assert chi2.pvalue > 1e-3, chi2
  num_edges = edges.sum((1, 2)) // 2
  classes = np.array([7, 8, 9, 10, 12])
  observed = np.array([(num_edges == c).sum() for c in classes])
  assert observed.sum() == len(num_edges)  # never 11 or <= 6 edges
  assert stats.chisquare(observed, np.array([0.25, 0.1875, 0.0625, 0.25, 0.25]) * 10_000).pvalue > 1e-3
  # Edges along each axis: 4, 2 (a face half, fixed by one other coordinate) or 1.
  per_axis = edges.sum(1) // 2
  assert np.isin(per_axis, (1, 2, 4)).all()
  # Other sampled parts: uniform potion maps (48), stone maps (8), rotations (4).
  for values, n in ((np.asarray(chems.potion_map_index), 48), (np.asarray(chems.stone_map_index), 8),
                    (np.asarray(chems.rotation), 4)):
    assert stats.chisquare(np.bincount(values, minlength=n)).pvalue > 1e-3


def test_graph_table_matches_spec():
  assert len(aenv.GRAPHS) == 109
  num_edges = aenv.GRAPHS.sum((1, 2)) // 2
  assert sorted(set(num_edges.tolist())) == [7, 8, 9, 10, 12]
  for n, count, prob in ((12, 1, 1 / 4), (10, 12, 1 / 48), (9, 12, 1 / 192), (8, 36, 1 / 192),
                         (7, 48, 1 / 192)):
    assert (num_edges == n).sum() == count
    np.testing.assert_allclose(aenv.GRAPH_PRIOR[num_edges == n], prob)
  np.testing.assert_allclose((aenv.GRAPH_PRIOR * num_edges).sum(), 9.3125)


@pytest.mark.slow
def test_trial_start_marginals():
  """§12.10: stone indicators (1,3,3,1)/8 and colours uniform at trial start (chi-square)."""
  params = aenv.make_params(L_EVAL)
  keys = jax.random.split(jax.random.key(4), 4000)
  obs, _ = jax.jit(jax.vmap(aenv.reset, in_axes=(0, None)), static_argnums=1)(keys, params)
  obs = np.asarray(obs)
  indicator = np.round(obs[:, [3, 8, 13]] * 3).astype(int).ravel()
  counts = np.array([(indicator == v).sum() for v in (-3, -1, 1, 3)])
  assert stats.chisquare(counts, np.array([1, 3, 3, 1]) / 8 * counts.sum()).pvalue > 1e-3
  colours = np.round((obs[:, 15::2] + 1) * 3).astype(int).ravel()
  assert stats.chisquare(np.bincount(colours, minlength=6)).pvalue > 1e-3
