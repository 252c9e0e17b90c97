"""What the world model reads besides the paper's tokens: the three additions, in one place.

The paper's model (`world_model`) embeds each token from its one-hots and predicts o_{t+1}
from e_t alone. Three switches of `ModelConfig`, none of them in the paper, condition it on
more, and all of them live here:

* `action_features`: token t also gets Dense of the features of the stone and the potion that
  a_t selects (`selection.action_features`), so the model need not learn the action layout
  before it can learn what a potion does.
* `outcome_memory`: token t also gets Dense of the outcome memory after o_t and of its reads
  for a_t (`memory.token_features`): what each potion colour did to each stone feature so far.
  The memory is this module's state: a table after each token, computed from whole sequences
  in training (`sequence_state`) and updated token by token in a cache or a search tree
  (`memory.update`).
* `copy_edit_head`: the observation head's GRU also reads, at dimension i, the value o_t[i],
  whether dimension i belongs to the stone or the potion a_t selects and (with the memory) the
  recorded outcome of that dip (`CopyEditInputs`), plus the indicator that the memory recorded
  for the features being drawn (`ObsHead`'s `indicators`).

`WorldModel` holds one `Conditioning` and calls it at three places: the token embedding
(`add_to_tokens`), the observation head's inputs (`head_inputs`) and the value and belief heads'
inputs (`heads_state`). It shares the world model's parameter scope (`flax.linen.share_scope`),
so its layers keep the names they had at the top of the world model's parameters (`select_embed`,
`memory_embed`, `copy_edit`) and every committed checkpoint restores as it was saved. With all
three switches off it has no parameters and no state, and the world model is the paper's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from mbalchemy.env import constants as C
from mbalchemy.model import encoding as enc
from mbalchemy.model import memory as memory_lib
from mbalchemy.model import selection
from mbalchemy.model.config import ModelConfig


# -- what a config conditions on (static: the caches and the search read these) ----------------

def has_state(config: ModelConfig) -> bool:
  """The model carries a state between tokens: the outcome memory's table."""
  return config.outcome_memory


def reads_last_token(config: ModelConfig) -> bool:
  """A single-token step needs the previous token's o and a besides the cache's keys and
  values (the memory's update and the copy-and-edit head read them)."""
  return config.outcome_memory or config.copy_edit_head


def head_reads_token(config: ModelConfig) -> bool:
  """The observation head reads o_t and a_t (and the state, if any) besides e_t."""
  return config.copy_edit_head


def head_reads_indicators(config: ModelConfig) -> bool:
  """The observation head's GRU reads the indicators the memory recorded (`ObsHead`)."""
  return config.copy_edit_head and config.outcome_memory


# -- the copy-and-edit head's inputs --------------------------------------------------------

def _dim_tables():
  """Which observation dims belong to each stone slot [3, 39] and potion slot [12, 39], and
  where feature j of stone s lives [3, 3, 39]."""
  stone = np.zeros((C.NUM_STONES, enc.OBS_DIM), np.float32)
  feature = np.zeros((C.NUM_STONES, 3, enc.OBS_DIM), np.float32)
  potion = np.zeros((C.NUM_POTIONS, enc.OBS_DIM), np.float32)
  for s in range(C.NUM_STONES):
    stone[s, C.STONE_FEATURES * s:C.STONE_FEATURES * (s + 1)] = 1
    for j in range(3):
      feature[s, j, C.STONE_FEATURES * s + j] = 1
  base = C.NUM_STONES * C.STONE_FEATURES
  for p in range(C.NUM_POTIONS):
    potion[p, base + C.POTION_FEATURES * p:base + C.POTION_FEATURES * (p + 1)] = 1
  return stone, feature, potion


_STONE_DIMS, _FEATURE_DIMS, _POTION_DIMS = _dim_tables()


class CopyEditInputs(nn.Module):
  """Per-dimension GRU inputs of the copy-and-edit head: float32[..., 39, 3 G].

  Row sums of learned tables indexed by o_t[i] (per dimension), by the two flags "dim i is in
  the stone / the potion a_t selects", and by the recorded outcome of a_t's dip for the
  stone's feature dims (`memory.token_features`' `exact`, zeros when unknown).
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, obs_onehot, actions, exact=None):
    g3 = 3 * self.config.gru_hidden
    init = nn.initializers.normal(0.1)
    current = self.param("current", init, (enc.OBS_DIM, enc.MAX_VOCAB, g3))
    flags = self.param("flags", init, (2, enc.OBS_DIM, g3))
    stone, potion, _ = selection.action_slots(actions, jnp.float32)
    in_stone = stone @ jnp.asarray(_STONE_DIMS)  # [..., 39]
    in_potion = potion @ jnp.asarray(_POTION_DIMS)
    x = (jnp.einsum("...dv,dvg->...dg", obs_onehot.astype(jnp.float32), current)
         + in_stone[..., None] * flags[0] + in_potion[..., None] * flags[1])
    if exact is not None:
      table = self.param("outcome", init, (enc.OBS_DIM, exact.shape[-1], g3))
      per_dim = jnp.einsum("...s,...jv,sjd->...dv", stone, exact.astype(jnp.float32),
                           jnp.asarray(_FEATURE_DIMS))  # [..., 39, 3]
      x = x + jnp.einsum("...dv,dvg->...dg", per_dim, table)
    return x


# -- the module -------------------------------------------------------------------------------

class Conditioning(nn.Module):
  """The additions' layers and the checks of what they need. Created by `WorldModel.setup`,
  which shares its scope with it (see the module docstring).

  Attributes:
    config: the world model's `ModelConfig`.
  """

  config: ModelConfig

  def setup(self):
    c = self.config
    dtype = jnp.dtype(c.dtype)
    if c.action_features:
      self.select_embed = nn.Dense(c.embed_dim, use_bias=False, dtype=dtype)
    if c.outcome_memory:
      self.memory_embed = nn.Dense(c.embed_dim, use_bias=False, dtype=dtype)
    if c.copy_edit_head:
      self.copy_edit = CopyEditInputs(c)

  def add_to_tokens(self, x: jax.Array, obs_onehot: jax.Array, actions: jax.Array,
                    state=None) -> jax.Array:
    """The token embeddings x [..., E] plus the additions' terms.

    Args:
      x: Dense of the token's one-hots, [..., E].
      obs_onehot: [..., 39, V] one-hot of o_t (with a state-carrying config and no `state`,
        whole sequences [..., T, 39, V]).
      actions: int[...] a_t.
      state: the memory table after token t [..., MEMORY_SIZE]; None computes it from whole
        sequences (`memory.sequence_memory`).
    """
    c = self.config
    if c.action_features:
      x = x + self.select_embed(selection.action_features(obs_onehot, actions))
    if c.outcome_memory:
      if state is None:
        state = memory_lib.sequence_memory(obs_onehot, actions)
      features, _ = memory_lib.token_features(state.astype(x.dtype), obs_onehot, actions)
      x = x + self.memory_embed(features)
    return x

  def sequence_state(self, obs_ids: jax.Array, actions: jax.Array):
    """The state after each token of whole sequences, [B, T, MEMORY_SIZE]; None without one."""
    if not has_state(self.config):
      return None
    return memory_lib.sequence_memory(jax.nn.one_hot(obs_ids, enc.MAX_VOCAB), actions)

  def sequence_states(self, obs_ids, actions, next_obs_ids):
    """(the state after o_0..o_{T-1}, the state after o_1..o_T) of whole sequences, each
    [B, T, MEMORY_SIZE]; (None, None) without one."""
    if not has_state(self.config):
      return None, None
    all_obs = jnp.concatenate([obs_ids, next_obs_ids[..., -1:, :]], axis=-2)
    # a_T is never read: padded.
    all_actions = jnp.concatenate([actions, jnp.zeros_like(actions[..., :1])], axis=-1)
    tables = self.sequence_state(all_obs, all_actions)
    return tables[..., :-1, :], tables[..., 1:, :]

  def check_step_state(self, state) -> None:
    """A single-token step of a state-carrying model needs the state after the token."""
    if has_state(self.config) and state is None:
      raise ValueError("this model's conditioning carries the outcome memory "
                       "(conditioning.has_state): a single-token step needs the memory table "
                       "after the token (mbalchemy.model.memory.update)")

  def head_inputs(self, obs_ids, actions, state=None) -> dict:
    """Keyword arguments of the observation head from o_t, a_t and the state ({} when the
    head reads e_t alone): `extra`, the per-dimension GRU inputs [..., 39, 3 G], and with a
    state `indicators`, the indicator table [..., 27, 4] (`ObsHead`)."""
    c = self.config
    if not head_reads_token(c):
      return {}
    if obs_ids is None or actions is None:
      raise ValueError("this model's observation head reads the last token "
                       "(conditioning.head_reads_token): it needs o_t's ids and a_t "
                       "(obs_ids=, actions=)")
    obs_onehot = jax.nn.one_hot(obs_ids, enc.MAX_VOCAB)
    if not has_state(c):
      return dict(extra=self.copy_edit(obs_onehot, actions))
    if state is None:
      raise ValueError("this model's conditioning carries the outcome memory "
                       "(conditioning.has_state): the observation head needs its table")
    state = state.astype(jnp.float32)
    exact = memory_lib.exact_outcome(state, obs_onehot, actions)
    return dict(extra=self.copy_edit(obs_onehot, actions, exact),
                indicators=memory_lib.indicator_table(state))

  def heads_state(self, next_state):
    """What the value and belief heads read of the state after o_{t+1} (None without one)."""
    if not has_state(self.config):
      return None
    if next_state is None:
      raise ValueError("this model's conditioning carries the outcome memory "
                       "(conditioning.has_state): the value and belief heads need its table "
                       "after o_{t+1}")
    return next_state
