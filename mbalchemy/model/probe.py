"""A linear probe of the hidden chemistry on e_t: an optional training-only auxiliary loss.

The world model has to infer the episode's chemistry from the history; the
paper trains it on the next-step likelihood alone. With `ModelConfig.chemistry_probe`
a linear layer reads the chemistry off every encoding e_t, and `train.probe_weight`
adds its cross-entropy to the training loss (the true chemistry is known for every
generated training episode). The probe never enters a prediction: the heads, the
likelihood and the planner read the same parameters as without it, and the
validation entropy is the same quantity. Its optimum at step t is the posterior
entropy of the chemistry given the history, so it pushes e_t to hold that posterior
in a linearly readable form.

Targets (latent terms, `env.chemistry.Chemistry`), 31 logits in this order:
  potion_perm  3 x 3-way  (latent dim of each perceived potion dimension)
  potion_signs 3 binary   (direction per latent dim)
  stone_signs  3 binary   (perceived = sign * latent, before rotation)
  edges        12 binary  (the cube edges of `constants.CUBE_EDGES`)
  rotation     4-way      (0 on levels without rotation)
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import constants as C

NUM_ROTATIONS = len(chem_lib.ROTATIONS)
# (vertex, axis) of each cube edge: edges[u, axis] with u ^ v = 1 << axis.
_EDGE_VERTEX = C.CUBE_EDGES[:, 0]
_EDGE_AXIS = np.log2(C.CUBE_EDGES[:, 1] ^ C.CUBE_EDGES[:, 0]).astype(np.int32)
NUM_BINARY = 3 + 3 + len(C.CUBE_EDGES)  # potion signs, stone signs, edges.
NUM_LOGITS = 3 * 3 + NUM_BINARY + NUM_ROTATIONS  # 31


class ChemistryProbe(nn.Module):
  """e [..., E] -> float32[..., 31] chemistry logits (one linear layer)."""

  @nn.compact
  def __call__(self, e: jax.Array) -> jax.Array:
    return nn.Dense(NUM_LOGITS, name="logits")(e.astype(jnp.float32))


def targets(chem: chem_lib.Chemistry) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(potion_perm int32[..., 3], binary float32[..., 18], rotation int32[...]) of chemistries."""
  edges = chem.edges[..., _EDGE_VERTEX, _EDGE_AXIS]  # [..., 12]
  binary = jnp.concatenate([chem.potion_signs > 0, chem.stone_signs > 0, edges], axis=-1)
  return chem.potion_perm.astype(jnp.int32), binary.astype(jnp.float32), chem.rotation.astype(jnp.int32)


def nll(logits: jax.Array, chem: chem_lib.Chemistry) -> jax.Array:
  """Cross-entropy in nats of each encoding's probe against its episode's chemistry.

  Args:
    logits: float32[B, T, 31] (`ChemistryProbe` on e_0..e_{T-1}).
    chem: the B episodes' chemistries (leaves with leading dim B).

  Returns:
    float32[B, T]: summed over the 9 categorical and binary targets.
  """
  perm, binary, rotation = targets(chem)
  b, t = logits.shape[:2]
  if perm.shape != (b, 3):
    raise ValueError(f"chemistry batch {perm.shape[:-1]} does not match the logits' batch {b}")
  perm_logits = logits[..., :9].reshape(b, t, 3, 3)
  bin_logits = logits[..., 9:9 + NUM_BINARY]
  rot_logits = logits[..., 9 + NUM_BINARY:]
  perm_nll = -jnp.sum(jax.nn.log_softmax(perm_logits) * jax.nn.one_hot(perm, 3)[:, None], (-2, -1))
  y = binary[:, None]
  bin_nll = jnp.sum(jnp.logaddexp(0.0, bin_logits) - y * bin_logits, -1)  # BCE with logits.
  rot_nll = -jnp.sum(jax.nn.log_softmax(rot_logits) * jax.nn.one_hot(rotation, NUM_ROTATIONS)[:, None], -1)
  return perm_nll + bin_nll + rot_nll
