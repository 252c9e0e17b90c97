"""The search's root Q approaches the exact Q of a tiny stochastic MDP."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import search as S
from mbalchemy.search import testing as toy

# LLVM -O0 makes compiles ~4x faster on CPU; the HLO (what is tested) is the same.
_search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"),
                  compiler_options={"xla_backend_optimization_level": 0})


_mdp = toy.three_state_mdp


def test_exact_q_values_by_hand():
  q = toy.exact_q_values(_mdp(), steps_left=1, discount=0.9)
  np.testing.assert_allclose(q[0], [0.75, 0.25, 0.8])
  q2 = toy.exact_q_values(_mdp(), steps_left=2, discount=0.9)
  v1 = q.max(1)
  np.testing.assert_allclose(q2[0, 1], 0.25 + 0.9 * (0.5 * v1[1] + 0.5 * v1[2]))


@pytest.mark.slow
@pytest.mark.parametrize("q_transform, tolerance", [("none", 0.06), ("minmax", 0.11)])
def test_root_q_approaches_exact_q(q_transform, tolerance):
  """Systematic K = 4 samples make the merged weights exactly 4 P, so the tree
  holds the exact expectation and only the search's averaging remains.

  Two steps to the horizon, paper's C1, C2, T, 8 seeds. Measured mean |error|
  of Q(best action), raw Q: 0.099 at 30 expansions, 0.048 at 3,000 (0.034 at
  10,000); min-max normalised Q: 0.169, 0.089 (0.066).
  """
  config = S.SearchConfig(num_samples=4, discount=0.9, episode_length=2,
                          q_transform=q_transform)
  exact = toy.exact_q_values(_mdp(), steps_left=2, discount=0.9)[0]
  best = int(np.argmax(exact))
  root = S.Root(payload=jnp.zeros(8, jnp.int32), step=jnp.zeros(8, jnp.int32),
                context=())
  errors = {}
  for num_expansions in (30, 3000):
    out = _search(_mdp(), jax.random.key(0), root, toy.toy_model(3, systematic=True),
                  config, num_expansions)
    errors[num_expansions] = np.mean(np.abs(np.asarray(out.root_values[:, best])
                                            - exact[best]))
  assert errors[3000] < tolerance
  assert errors[3000] < 0.6 * errors[30]
  np.testing.assert_array_equal(np.argmax(out.root_visits, -1), best)
  # N^(1/T) peaks at the best action in every search (P(best) about 0.8 at T = 0.55); the played
  # action is a draw from it, so only its support is checked (all 8 draws best would be a
  # property of the seeds, which XLA's rounding of the values can move).
  probs = np.asarray(out.action_probs)
  np.testing.assert_array_equal(np.argmax(probs, -1), best)
  assert (probs[:, best] > 0.5).all(), probs[:, best]
  assert (probs[np.arange(len(probs)), np.asarray(out.action)] > 0).all()
  # The stored chance weights are exactly 4 P at every expanded root action.
  t = jax.tree.map(lambda x: np.asarray(x[0]), out.tree)
  p = np.asarray(_mdp().transition_probs)
  for a in range(3):
    c = t.decision_children[0, a]
    w = np.zeros(3)
    np.add.at(w, t.decision_payload[1 + 4 * c + np.arange(4)], t.chance_weights[c])
    np.testing.assert_array_equal(w, 4 * p[0, a])


@pytest.mark.slow
@pytest.mark.parametrize("steps", [2, 3])
def test_max_backup_gives_the_exact_q_once_the_tree_is_full(steps):
  """backup="max" with systematic K = 4 samples (the exact expectation at every chance node):
  once every node within the horizon is expanded, every root Q equals Q* exactly, where the
  mean backup is still 0.05 away at 3,000 expansions (above)."""
  config = S.SearchConfig(num_samples=4, discount=0.9, episode_length=steps, backup="max",
                          played_action="value")
  exact = toy.exact_q_values(_mdp(), steps_left=steps, discount=0.9)[0]
  root = S.Root(payload=jnp.zeros(4, jnp.int32), step=jnp.zeros(4, jnp.int32), context=())
  out = _search(_mdp(), jax.random.key(1), root, toy.toy_model(3, systematic=True), config, 400)
  np.testing.assert_allclose(out.root_values, np.broadcast_to(exact, (4, 3)), atol=1e-5)
  # V of the root is the best Q; of every node, max over its expanded actions (leaf value 0).
  t = jax.tree.map(lambda x: np.asarray(x[0]), out.tree)
  np.testing.assert_allclose(t.decision_value[0], exact.max(), atol=1e-5)
  # The played action is the best Q's, whatever the visits say.
  np.testing.assert_array_equal(out.action, np.argmax(exact))
  np.testing.assert_array_equal(out.action_probs, np.eye(3)[[np.argmax(exact)] * 4])


def test_the_played_action_is_its_own_choice_of_the_backup():
  """`played_action` picks the root action whatever the backup: "value" plays the visited action
  of highest Q under the mean backup too (its probabilities are uniform over the tied best), and
  "visits" with T = 0 the most visited, so the two differ where visits and Q disagree; the
  Gumbel root, which plays its own action, refuses "value"."""
  root = S.Root(payload=jnp.zeros(8, jnp.int32), step=jnp.zeros(8, jnp.int32), context=())
  base = S.SearchConfig(discount=0.9, episode_length=2, temperature=0.0, c2=1.0)
  by_value = _search(_mdp(), jax.random.key(3), root, toy.toy_model(3),
                     dataclasses.replace(base, played_action="value"), 6)
  visits, values = np.asarray(by_value.root_visits), np.asarray(by_value.root_values)
  best = np.where(visits > 0, values, -np.inf)
  expected = (best == best.max(1, keepdims=True)) / (best == best.max(1, keepdims=True)).sum(
      1, keepdims=True)
  np.testing.assert_allclose(by_value.action_probs, expected, rtol=1e-6)
  assert all(expected[b, a] > 0 for b, a in enumerate(np.asarray(by_value.action)))
  by_visits = _search(_mdp(), jax.random.key(3), root, toy.toy_model(3), base, 6)
  np.testing.assert_array_equal(by_visits.root_visits, visits)  # The same search ...
  most = visits == visits.max(1, keepdims=True)
  np.testing.assert_allclose(by_visits.action_probs, most / most.sum(1, keepdims=True), rtol=1e-6)
  assert not np.allclose(by_visits.action_probs, by_value.action_probs)  # ... played otherwise.
  with pytest.raises(ValueError, match="played_action='value'.*'visits' with root_selection"):
    S.SearchConfig(root_selection="gumbel", played_action="value")


def test_certain_roots_back_up_by_max_and_play_the_best_q():
  """`max_backup_support=n`: a search whose root's `support` is at most n is, on the same key,
  the search with `backup="max"` and `played_action="value"` (every visit and played action
  exactly, every Q and V to float rounding); the others, and roots without a support, are the
  configured mean-backup search."""
  base = S.SearchConfig(num_samples=4, discount=0.9, episode_length=3, temperature=0.0)
  switched = dataclasses.replace(base, max_backup_support=2)
  bellman = dataclasses.replace(base, backup="max", played_action="value")
  model, key = toy.toy_model(3), jax.random.key(4)
  support = jnp.array([1, 3, 2, 7, 1, 40], jnp.int32)
  root = S.Root(payload=jnp.array([0, 0, 1, 1, 2, 2], jnp.int32), step=jnp.zeros(6, jnp.int32),
                context=(), support=support)
  out = _search(_mdp(), key, root, model, switched, 60)
  mean = _search(_mdp(), key, root, model, base, 60)
  best = _search(_mdp(), key, root, model, bellman, 60)
  certain = np.asarray(support) <= 2
  fields = lambda o: {"visits": o.root_visits, "values": o.root_values, "probs": o.action_probs,
                      "action": o.action, "V": o.tree.decision_value,
                      "Q": o.tree.chance_value, "N": o.tree.chance_visits}
  # Integers exactly; values to float rounding (the programs differ, so XLA's fusions may).
  close = lambda a, b, name: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5,
                                                        atol=1e-6, err_msg=name)
  for name, got in fields(out).items():
    want = np.where(certain.reshape((-1,) + (1,) * (np.ndim(got) - 1)),
                    np.asarray(fields(best)[name]), np.asarray(fields(mean)[name]))
    close(got, want, name)
  # The two backups really differ on these roots, so the test can fail.
  assert not np.array_equal(np.asarray(best.root_values), np.asarray(mean.root_values))
  # No support counted (a learned model's root): never certain.
  blind = _search(_mdp(), key, root._replace(support=None), model, switched, 60)
  for name, got in fields(blind).items():
    close(got, fields(mean)[name], name)


def test_the_certain_search_switch_refuses_what_it_cannot_switch():
  for bad in (dict(max_backup_support=-1), dict(max_backup_support=1.5),
              dict(max_backup_support=1, backup="max", played_action="value"),
              dict(max_backup_support=1, root_selection="gumbel")):
    with pytest.raises(ValueError, match=r"SearchConfig.max_backup_support=.*expected"):
      S.SearchConfig(**bad)
  # The best Q played everywhere, the max backup where the root is certain: nothing to refuse.
  assert S.SearchConfig(max_backup_support=1, played_action="value").played_action == "value"
