"""The value head: the rest of the trial's worth if the chemistry were revealed (not in the paper).

The tree search prices a new leaf by a value (`mbalchemy.search.values`). With the oracle or
the exact Bayesian model that value is `mbalchemy.env.optimum.trial_value` under the chemistry
behind the sample ("revealed"): the learned model has no chemistry to reveal, so it learns the
value instead. The training target of step t is `trial_value(s_{t+1})` under the episode's
true chemistry (`data.generate(..., value_discount=)`), the state after a_t. The data are
uniform-random, so the actions do not depend on the chemistry and the regression's optimum is
the posterior mean E[V*(s_{t+1}) | o_0..o_{t+1}, a_0..a_t]: what "revealed" draws once per
leaf from the posterior, averaged over the posterior.

Inputs (for the state s_{t+1} after token t, so that the K children of one chance node share
e_t and differ in their sampled observation):

* e_t, the backbone's encoding of the history through a_t (the chemistry inferred so far);
* the one-hot ids of o_{t+1} (the items left and what the stones show);
* with a conditioning state (`conditioning.has_state`), the outcome memory after o_{t+1}
  (what every potion colour is known to do, the transition into o_{t+1} included);
* the steps left in the trial after s_{t+1} (one-hot, 1..20).

Output: float32 value in return units (the head's last layer is scaled by `VALUE_SCALE`).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mbalchemy.env import constants as C
from mbalchemy.model import encoding as enc

VALUE_SCALE = 10.0  # The head predicts value / VALUE_SCALE (targets lie in [0, 45]).


def steps_left_onehot(position) -> jax.Array:
  """float32[..., 20]: one-hot of the steps left in the trial at step `position` (1..20)."""
  left = C.STEPS_PER_TRIAL - jnp.asarray(position) % C.STEPS_PER_TRIAL  # 1..20
  return jax.nn.one_hot(left - 1, C.STEPS_PER_TRIAL)


def head_inputs(e, next_obs_ids, memory, position, dtype) -> jax.Array:
  """[..., F]: what the value and belief heads read for the state after token t: e_t (unless
  None), the one-hot ids of o_{t+1}, the steps left in the trial and (if not None) the memory
  after o_{t+1}."""
  obs = jax.nn.one_hot(next_obs_ids, enc.MAX_VOCAB, dtype=dtype)
  batch = next_obs_ids.shape[:-1]
  parts = [] if e is None else [e.astype(dtype)]
  parts += [obs.reshape(batch + (enc.OBS_DIM * enc.MAX_VOCAB,)),
            jnp.broadcast_to(steps_left_onehot(position), batch + (C.STEPS_PER_TRIAL,)
                             ).astype(dtype)]
  if memory is not None:
    parts.append(memory.astype(dtype))
  return jnp.concatenate(parts, axis=-1)


def hidden_layers(x, hidden: int, dtype) -> jax.Array:
  """The heads' two hidden ReLU layers (call inside an `nn.compact` method)."""
  for i in range(2):
    x = nn.relu(nn.Dense(hidden, dtype=dtype, name=f"hidden_{i}")(x))
  return x


class ValueHead(nn.Module):
  """(e_t [..., E], ids of o_{t+1} [..., 39], memory after o_{t+1} [..., M] or None, step t + 1
  [...]) -> float32[...], the estimated revealed value of s_{t+1}.

  Attributes:
    hidden: width of the two hidden ReLU layers.
    dtype: compute dtype of the dense layers (the output is float32).
  """

  hidden: int = 256
  dtype: str = "float32"

  @nn.compact
  def __call__(self, e, next_obs_ids, memory, position):
    dtype = jnp.dtype(self.dtype)
    x = hidden_layers(head_inputs(e, next_obs_ids, memory, position, dtype), self.hidden, dtype)
    out = nn.Dense(1, dtype=dtype, name="out")(x)[..., 0]
    return out.astype(jnp.float32) * VALUE_SCALE
