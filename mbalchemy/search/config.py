"""Static hyperparameters of the tree search (paper Table 'tree search')."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax.numpy as jnp

# Symbolic Alchemy's episode: 10 trials of 20 steps (`mbalchemy.env.constants`; a test holds them
# equal). The core imports no environment, so the defaults are plain numbers.
EPISODE_LENGTH = 200
TRIAL_LENGTH = 20


@dataclasses.dataclass(frozen=True)
class SearchConfig:
  """Hyperparameters of Algorithm 1; hashable, so it can be a static jit arg.

  Attributes:
    num_samples: K, model samples per chance node (paper: 3).
    discount: gamma (paper: 0.99).
    c1: exploration constant C1 of the selection score (paper: 0.57).
    c2: exploration constant C2 of the selection score (paper: 16.15).
    temperature: T of the root action probabilities N^(1/T) (paper: 0.55);
      0 means argmax with ties broken uniformly at random.
    episode_length: number of agent steps of an episode; a decision node at
      step `episode_length` is terminal (value 0, never expanded).
    q_transform: how Q enters the selection score: "none" (Algorithm 1 as
      printed: raw Q, unvisited actions 0) or "minmax" (MuZero's
      normalisation of Q to [0, 1] by the range of Q values backed up in the
      tree, unvisited actions 0; see `action_selection.normalize_values`).
    max_depth: static length D of the path buffer: the most chance nodes on a
      root-to-leaf path. A decision node at depth D is treated like a terminal
      one (value 0). None means `episode_length`, so only the horizon binds.
    horizon: where the search's lookahead ends: "episode" (Algorithm 1: at
      step `episode_length`) or "trial" (at the end of the root's trial, step
      `trial_length * (root_step // trial_length + 1)`; a decision node there
      is terminal, so no expansion is spent among the next trial's unknown
      items).
    trial_length: steps per trial (for `horizon="trial"` and the leaf values).
    leaf_value: the value of a new leaf: "zero" (Algorithm 1) or "cash_in"
      (the model's `heuristic_value`; the Alchemy adapters': the return of
      putting the positive stones into the cauldron now)
      or "revealed" (the model's own value of the sample, `Expansion.values`:
      the rest of the trial's optimum under the chemistry that produced it;
      true-chemistry and Bayes models built with `value_discount`; the learned model
      draws the chemistry from its belief head) or "learned" (the
      learned model's value head: its estimate of the posterior mean of the
      revealed value, `learned_model(values=True)`).
      A leaf at or beyond the horizon is worth 0 either way.
    root_selection: "uct" (Algorithm 1: the selection score at the root too)
      or "gumbel" (Gumbel-top-k and sequential halving over the root actions,
      `mbalchemy.search.gumbel`, which also chooses the played action: then
      `played_action` must be "visits" and the temperature is unused).
    gumbel_actions: m, the root actions considered by the Gumbel root.
    gumbel_c_visit, gumbel_c_scale: the constants of sigma(q) (Danihelka et
      al. 2022: 50 and 0.1).
    backup: "mean" (Algorithm 1: Q is the mean of the returns through the
      chance node) or "max" (Bellman: Q = r + gamma * the weighted mean over
      the outcomes of V, V = max(leaf value, Q of the expanded actions); no
      dilution of a good action's Q by the exploration below it). Pair it
      with `played_action="value"`: under "max" the visits do not rank the
      actions by value, and an action that only postpones the best plan by a
      step can collect the most.
    played_action: which root action the search plays (with the UCT root):
      "visits" (Algorithm 1: drawn from N^(1/T); T = 0 is the most visited,
      ties uniform) or "value" (the visited root action of highest Q, ties
      uniform; the temperature is then unused).
    first_trial_budget: a planner's budget schedule (`search` itself does not
      read it): the searches of the first trial (steps before `trial_length`),
      where the chemistry is least known, get this many times the planner's
      expansions; 1 spends the same budget at every step.
    max_backup_support: n >= 0: a search whose root belief holds at most n
      hypotheses (`Root.support`: the Bayes model's posterior support; the
      true-chemistry model's is 1; the learned model's with belief particles,
      the distinct chemistries among them) backs up by max and plays the visited root
      action of highest Q, as `backup="max"` with `played_action="value"`
      does; the other searches keep `backup` and `played_action`. With n = 1
      the Bellman backup runs exactly where the model is certain, so its leaf
      values are exact, not one noisy draw. 0: off. Roots without a support
      (the learned model without particles) are never certain.
    history_cut: the learned planner with belief particles keeps at its root
      only the particles whose chemistry explains every step of the real
      history so far (`particles.condition_on_history`, the rules the tree
      applies to its own steps); a history that none explains keeps them all.
      False: the real history reaches the particles only through the belief
      head. The other planners refuse True.
    certain_plan: a planner option (`search` itself does not read it): at a
      real step whose root belief holds one chemistry (`Root.support` 1), play
      the first action of that chemistry's optimal plan for the rest of the
      trial (`mbalchemy.env.plans.next_action`) instead of the search's
      action; the other steps play the search's. What a search with exact
      leaf values converges to when the belief is certain, without its
      sampling noise. Planners whose roots have no support refuse True.
  """
  num_samples: int = 3
  discount: float = 0.99
  c1: float = 0.57
  c2: float = 16.15
  temperature: float = 0.55
  episode_length: int = EPISODE_LENGTH
  max_depth: int | None = None
  q_transform: str = "minmax"
  horizon: str = "episode"
  trial_length: int = TRIAL_LENGTH

  Q_TRANSFORMS = ("none", "minmax")
  leaf_value: str = "zero"
  root_selection: str = "uct"
  gumbel_actions: int = 16
  gumbel_c_visit: float = 50.0
  gumbel_c_scale: float = 0.1
  backup: str = "mean"
  played_action: str = "visits"
  first_trial_budget: int = 1
  max_backup_support: int = 0
  history_cut: bool = False
  certain_plan: bool = False

  BACKUPS = ("mean", "max")
  PLAYED_ACTIONS = ("visits", "value")
  ROOT_SELECTIONS = ("uct", "gumbel")
  HORIZONS = ("episode", "trial")
  LEAF_VALUES = ("zero", "cash_in", "revealed", "learned")

  def __post_init__(self):
    def _check(ok, name, expected):
      if not ok:
        raise ValueError(
            f"SearchConfig.{name}={getattr(self, name)!r}: expected {expected}.")
    _check(isinstance(self.num_samples, int) and self.num_samples >= 1,
           "num_samples", "an int >= 1")
    _check(0.0 <= self.discount <= 1.0, "discount", "a float in [0, 1]")
    _check(self.c2 > 0.0, "c2", "a float > 0")
    _check(self.temperature >= 0.0, "temperature", "a float >= 0")
    _check(isinstance(self.episode_length, int) and self.episode_length >= 1,
           "episode_length", "an int >= 1")
    _check(self.max_depth is None
           or (isinstance(self.max_depth, int) and self.max_depth >= 1),
           "max_depth", "None or an int >= 1")
    _check(self.q_transform in self.Q_TRANSFORMS, "q_transform",
           f"one of {self.Q_TRANSFORMS}")
    _check(self.horizon in self.HORIZONS, "horizon", f"one of {self.HORIZONS}")
    _check(self.root_selection in self.ROOT_SELECTIONS, "root_selection",
           f"one of {self.ROOT_SELECTIONS}")
    _check(isinstance(self.gumbel_actions, int) and self.gumbel_actions >= 1, "gumbel_actions",
           "an int >= 1")
    _check(self.gumbel_c_visit >= 0 and self.gumbel_c_scale > 0, "gumbel_c_scale",
           "c_visit >= 0 and c_scale > 0")
    _check(self.backup in self.BACKUPS, "backup", f"one of {self.BACKUPS}")
    _check(self.played_action in self.PLAYED_ACTIONS, "played_action",
           f"one of {self.PLAYED_ACTIONS}")
    _check(self.root_selection != "gumbel" or self.played_action == "visits", "played_action",
           "'visits' with root_selection='gumbel' (the Gumbel root chooses the played action)")
    _check(self.leaf_value in self.LEAF_VALUES, "leaf_value", f"one of {self.LEAF_VALUES}")
    _check(isinstance(self.trial_length, int) and self.trial_length >= 1, "trial_length",
           "an int >= 1")
    _check(isinstance(self.first_trial_budget, int) and self.first_trial_budget >= 1,
           "first_trial_budget", "an int >= 1")
    _check(isinstance(self.history_cut, bool), "history_cut", "a bool")
    _check(isinstance(self.certain_plan, bool), "certain_plan", "a bool")
    _check(isinstance(self.max_backup_support, int) and self.max_backup_support >= 0,
           "max_backup_support", "an int >= 0")
    _check(self.max_backup_support == 0 or (self.backup == "mean"
                                            and self.root_selection == "uct"),
           "max_backup_support", "0 unless backup='mean' and root_selection='uct' (it switches "
           "those searches to the max backup and the best Q)")

  @property
  def path_length(self) -> int:
    """D, the static length of path buffers."""
    return self.episode_length if self.max_depth is None else self.max_depth

  def horizon_end(self, root_step):
    """The step at which the lookahead of a search from `root_step` ends (terminal nodes)."""
    if self.horizon == "episode":
      return self.episode_length
    trial_end = (root_step // self.trial_length + 1) * self.trial_length
    return jnp.minimum(trial_end, self.episode_length)

  @classmethod
  def from_mapping(cls, config: Mapping[str, Any]) -> "SearchConfig":
    """Builds a config from a dict / `ml_collections.ConfigDict`."""
    values = dict(config.items())
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
      raise ValueError(f"Unknown SearchConfig fields {unknown}; "
                       f"expected a subset of {sorted(fields)}.")
    return cls(**values)
