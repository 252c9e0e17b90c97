"""Step-by-step equality with dm_alchemy on the exported fixtures (spec §12.14)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from tests.conftest import L_EVAL, L_ROT, items_from_trials, load_fixture


def _replay(level, episode):
  params = aenv.make_params(level)
  chem = aenv.chemistry_from_dict(episode["chemistry"])
  items = items_from_trials(episode["trials"])

  @jax.jit
  def run(chem, items, actions):
    obs0, s = aenv.reset_fixed(chem, items, params)

    def body(s, a):
      o, s, r, d, info = aenv.step(None, s, a, params)
      return s, (o, r, d, info["step_type"], info["discount"])

    _, out = jax.lax.scan(body, s, actions)
    return obs0, out

  obs0, (obs, rewards, dones, step_types, discounts) = run(chem, items, jnp.array(episode["actions"]))
  return np.concatenate([np.asarray(obs0)[None], obs]), rewards, dones, step_types, discounts


@pytest.mark.slow
@pytest.mark.parametrize("level", [L_EVAL, L_ROT])
def test_replay_matches_dm_alchemy(level):
  data = load_fixture(f"trajectories_{level}.json")
  assert data["level"] == level and len(data["episodes"]) == 10
  for i, ep in enumerate(data["episodes"]):
    obs, rewards, dones, step_types, discounts = _replay(level, ep)
    ref_obs = np.array(ep["observations"], np.float32)
    assert obs.shape == ref_obs.shape == (201, 39)
    np.testing.assert_allclose(obs, ref_obs, atol=1e-6, rtol=0, err_msg=f"episode {i}")
    np.testing.assert_array_equal(rewards, np.array(ep["rewards"], np.float32), err_msg=f"episode {i}")
    assert ep["step_types"][0] == aenv.FIRST
    np.testing.assert_array_equal(step_types, ep["step_types"][1:], err_msg=f"episode {i}")
    np.testing.assert_array_equal(dones, np.array(ep["step_types"][1:]) == aenv.LAST)
    np.testing.assert_array_equal(discounts, np.where(np.arange(1, 201) == 200, 0.0, 1.0))


def test_fixture_chemistries_round_trip():
  """The fixture encodings parse to valid chemistries whose derived indices match."""
  for level in (L_EVAL, L_ROT):
    for ep in load_fixture(f"trajectories_{level}.json")["episodes"]:
      c = ep["chemistry"]
      chem = aenv.chemistry_from_dict(c)
      assert int(chem.potion_map_index) == c["potion_map_index"]
      assert int(chem.stone_map_index) == c["stone_map_index"]
      assert int(chem.rotation) == c["rotation_index"]
      assert int(chem.num_edges) == c["num_edges"]
      np.testing.assert_array_equal(aenv.cube_edge_flags(chem.edges), c["edges_present_in_cube_edge_order"])
