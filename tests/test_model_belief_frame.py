"""The belief head's perceived frame (`belief.in_frame`) and its memory-only inputs: a bijection
onto the same chemistries with the meaning a dip shows, and a head that never reads e_t."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import constants as C
from mbalchemy.model import belief, memory as M, testing
from mbalchemy.train import losses

HYP = wm.bayes.hypotheses(aenv.make_params()).chemistry  # every chemistry of the level
LATENT = jax.jit(belief.chemistry_factors)(HYP)
PERCEIVED = jax.jit(lambda f: belief.in_frame(f, "perceived"))(LATENT)


def _codes(f):
  return ((np.asarray(f.stone_map) * 48 + np.asarray(f.potion_map)) * 109 + np.asarray(f.graph))


def test_the_perceived_frame_is_a_bijection_and_an_involution():
  assert len(set(_codes(PERCEIVED).tolist())) == len(_codes(LATENT)) == 41_856
  back = jax.jit(lambda f: belief.in_frame(f, "perceived"))(PERCEIVED)
  for a, b in zip(back, LATENT):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  np.testing.assert_array_equal(np.asarray(PERCEIVED.stone_map), np.asarray(LATENT.stone_map))
  with pytest.raises(ValueError, match="belief frame 'rotated'"):
    belief.in_frame(LATENT, "rotated")


@pytest.mark.parametrize("h", [0, 7, 12_345, 41_855])
def test_perceived_factors_are_what_the_stones_show(h):
  """Perceived potion signs are stone_signs * potion_signs (a colour's direction as the stones
  show it), and the perceived graph has the latent edge at v along k at vertex s * v."""
  chem = jax.tree.map(lambda x: np.asarray(x[h]), HYP)
  p = jax.tree.map(lambda x: int(x[h]), PERCEIVED)
  signs = np.asarray(chem_lib.SIGN_VECTORS)
  np.testing.assert_array_equal(signs[p.potion_map % 8], chem.stone_signs * chem.potion_signs)
  assert p.potion_map // 8 == int(LATENT.potion_map[h]) // 8  # the same axes
  edges, seen = np.asarray(chem.edges), np.asarray(chem_lib.GRAPHS)[p.graph]
  coords = np.asarray(C.VERTEX_COORDS)
  for v in range(C.NUM_VERTICES):
    w = int(np.flatnonzero((coords == coords[v] * chem.stone_signs).all(1))[0])
    np.testing.assert_array_equal(seen[w], edges[v])


@pytest.mark.slow
def test_draw_returns_the_chemistry_of_a_peaked_head_in_either_frame():
  h = 12_345
  for frame, f in (("latent", LATENT), ("perceived", PERCEIVED)):
    logits = belief.Factors(*(jnp.where(jnp.arange(n) == int(x[h]), 50.0, 0.0)
                              for n, x in zip(belief.FACTOR_SIZES, f)))
    chem = belief.draw(logits, jax.random.key(0), frame)
    for a, b in zip(jax.tree.leaves(chem), jax.tree.leaves(jax.tree.map(lambda x: x[h], HYP))):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Its cross-entropy is ~0 against the targets of its frame.
    target = jax.tree.map(lambda x: x[0], belief.targets(
        jax.tree.map(lambda x: x[h:h + 1], HYP), frame))
    assert float(belief.cross_entropy(logits, target)) < 1e-6


@pytest.mark.slow
def test_a_memory_only_head_ignores_e_and_the_loss_uses_its_frame():
  net = wm.WorldModel(testing.tiny_config(outcome_memory=True, belief_head=True,
                                          belief_frame="perceived", belief_inputs="memory",
                                          value_hidden=8))
  params = testing.random_params(net)
  ids = jnp.zeros((2, C.OBS_DIM), jnp.int32)
  table = jax.random.bernoulli(jax.random.key(1), 0.1, (2, M.MEMORY_SIZE)).astype(jnp.float32)
  e1, e2 = (jax.random.normal(jax.random.key(k), (2, net.config.embed_dim)) for k in (2, 3))
  out1 = net.apply(params, e1, ids, table, jnp.array([5, 25]), method=wm.WorldModel.belief)
  out2 = net.apply(params, e2, ids, table, jnp.array([5, 25]), method=wm.WorldModel.belief)
  for a, b in zip(out1, out2):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # The loss scores the perceived indices: a head peaked on them has ~0 error.
  chem = jax.tree.map(lambda x: x[:2], HYP)
  t = belief.targets(chem, "perceived")
  logits = belief.Factors(*(jnp.broadcast_to(jnp.where(jnp.arange(n) == x[:, None], 50.0, 0.0)[:, None],
                                             (2, C.EPISODE_LENGTH, n))
                            for n, x in zip(belief.FACTOR_SIZES, t)))
  assert float(losses.belief_errors(logits, chem, "perceived")[0]) < 1e-6
  assert float(losses.belief_errors(logits, chem, "latent")[0]) > 10.0
  with pytest.raises(ValueError, match="belief_inputs='memory'"):
    testing.tiny_config(belief_head=True, belief_inputs="memory")
