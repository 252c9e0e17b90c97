"""Baseline agents: the exact oracle, the random heuristic, the uniform random policy."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy.env import evaluation_set
from tests.conftest import L_EVAL, L_ROT, ROOT, load_fixture

PARAMS = aenv.make_params(L_EVAL)


def _within(mean, se, target, k=3.0):
  return abs(mean - target) <= k * se


def test_shipped_evaluation_set_equals_fixture():
  es = evaluation_set.load()
  ref = load_fixture("evaluation_set.json")
  assert es.size == 1000
  for i in (0, 1, 500, 999):
    ep = ref["episodes"][i]
    chem = aenv.chemistry_from_dict(ep["chemistry"])
    for f in ("potion_perm", "potion_signs", "stone_signs", "rotation", "edges"):
      np.testing.assert_array_equal(getattr(es.chemistry, f)[i], getattr(chem, f))
    np.testing.assert_array_equal(es.items.stones[i], [t["stones"] for t in ep["trials"]])
    np.testing.assert_array_equal(es.items.potions[i], [t["potions"] for t in ep["trials"]])
  np.testing.assert_array_equal(es.search_oracle.sum(1),
                                [e["released_returns"]["search_oracle"] for e in ref["episodes"]])
  assert es.first(10).size == 10
  with pytest.raises(ValueError, match="first=0 is out of range"):
    es.first(0)


@pytest.mark.slow
def test_oracle_equals_released_search_oracle_on_every_episode():
  es = evaluation_set.load()
  res = agents.evaluate_fixed(agents.exact_oracle, jax.random.key(0), PARAMS, es.chemistry, es.items)
  np.testing.assert_array_equal(res.trial_returns, es.search_oracle)
  assert round(float(res.returns.mean()), 3) == 288.529
  # The oracle is an upper bound on the released ideal observer, trial by trial.
  assert (res.trial_returns >= es.ideal_observer).all()


@pytest.mark.slow
def test_trial_plan_hand_case():
  """Full cube, identity maps, stones at (-,-,-), (-,-,-), (-,+,+), potions +x, +y, +z and 9 x -x.

  Only one +x exists, so only one stone can reach (+,+,+) (15): either stone 0 (via +x, +y, +z,
  stone 2 stays at +1) or stone 2 (via +x, then stone 0 reaches (-,+,+) = +1 with +y, +z): 16.
  """
  chem = aenv.Chemistry(potion_perm=jnp.arange(3), potion_signs=jnp.ones(3, jnp.int32),
                        stone_signs=jnp.ones(3, jnp.int32), rotation=jnp.int32(0),
                        edges=jnp.asarray(aenv.GRAPHS[0] | True))
  stones = jnp.array([0, 0, 6])        # (-,-,-), (-,-,-), (-,+,+)
  potions = jnp.array([1, 3, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0])  # +x, +y, +z, then -x only
  actions, best = agents.trial_plan(chem, stones, potions, PARAMS)
  assert float(best) == 16.0
  obs, s = aenv.reset_fixed(chem, aenv.Items(stones=jnp.tile(stones, (10, 1)),
                                             potions=jnp.tile(potions, (10, 1))), PARAMS)
  total = 0.0
  for a in actions:
    obs, s, r, _, _ = aenv.step(None, s, int(a), PARAMS)
    total += float(r)
  assert total == 16.0


@pytest.mark.slow
def test_random_heuristic_on_evaluation_set():
  """dm_alchemy's RandomActionBot: 147.34 +- 1.56 on this set (spec §11), paper 145.7 +- 1.5."""
  es = evaluation_set.load()
  res = agents.evaluate_fixed(agents.random_heuristic, jax.random.key(1), PARAMS, es.chemistry, es.items)
  s = agents.summarize(res.returns)
  assert _within(s["mean"], s["se"], 147.34), s
  # No learning: every trial's mean is in the same band (spec: 13.9-15.6).
  per_trial = res.trial_returns.mean(0)
  assert (per_trial > 12.5).all() and (per_trial < 17.0).all(), per_trial


def test_random_heuristic_uses_only_the_observation():
  reset = jax.jit(aenv.reset, static_argnums=1)  # One program, not one per primitive.
  obs, state = reset(jax.random.key(2), PARAMS)
  _, other = reset(jax.random.key(3), PARAMS)
  act = jax.jit(agents.random_heuristic.act, static_argnums=7)
  k = jax.random.key(4)
  a1, _ = act(None, k, (), obs, 0.0, 5, state, PARAMS)
  a2, _ = act(None, k, (), obs, 0.0, 5, other, PARAMS)
  assert int(a1) == int(a2)
  assert not agents.random_heuristic.privileged and agents.exact_oracle.privileged


@pytest.mark.slow
@pytest.mark.parametrize("level,target,seed", [(L_EVAL, 17.75, 11), (L_ROT, 17.05, 12)])
def test_uniform_random_policy(level, target, seed):
  res = agents.evaluate_random(agents.uniform_random, jax.random.key(seed), aenv.make_params(level), 2000)
  s = agents.summarize(res.returns)
  # Reference: 17.75 +- 0.60 / 17.05 +- 0.59 (n=1000); combine both standard errors.
  assert abs(s["mean"] - target) <= 3 * np.hypot(s["se"], 0.6), s


@pytest.mark.slow
def test_evaluate_baselines_cli(launch, tmp_path):
  out = tmp_path / "r.json"
  cmd = [os.path.join(ROOT, "experiments", "evaluate_baselines.py"), "--agent=oracle",
         "--evaluation_set", "--first=20", f"--output={out}"]
  proc = launch(cmd)
  assert proc.returncode == 0, proc.stderr
  data = json.loads(out.read_text())
  assert {"agent", "level", "n", "mean", "se", "per_trial", "wall_s"} <= data.keys()
  es = evaluation_set.load(20)
  assert data["n"] == 20 and data["mean"] == pytest.approx(float(es.search_oracle.sum(1).mean()))
  # Existing output is not overwritten silently; bad flag values are named.
  proc = launch(cmd)
  assert proc.returncode != 0 and "exists" in proc.stderr
  proc = launch(cmd[:1] + ["--agent=nope"])
  assert proc.returncode != 0 and "nope" in proc.stderr and "oracle" in proc.stderr
