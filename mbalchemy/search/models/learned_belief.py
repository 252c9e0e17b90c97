"""The learned root's belief: chemistry particles drawn from the world model's belief head.

At each real step the learned planner draws N chemistries from the belief head's posterior
after the real history (`with_belief_particles`), optionally cut to those that explain the
real steps (`SearchConfig.history_cut`); inside the tree the rules then cut them further at
every node (`mbalchemy.search.models.particles`) and price the leaves by the trial optimum
under one of them (`learned.learned_model(..., belief_particles=N)`).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from mbalchemy.model import memory as memory_lib
from mbalchemy.model.world_model import WorldModel
from mbalchemy.search import protocol
from mbalchemy.search.models import particles as particles_lib


def with_belief_particles(net: WorldModel, params, key: chex.PRNGKey, root: protocol.Root,
                          num: int, history=None) -> protocol.Root:
  """`root` (batched, from `learned_root`) with `num` chemistry particles per search drawn from
  the belief head after the real history, for `learned_model(..., belief_particles=num)`,
  and its `support`: the number of distinct chemistries among them.

  `history`: None, or the real (obs floats [T + 1, 39], actions int [T]) shared by the batch:
  the root's mask then keeps only the particles that explain its first `root.step` steps
  (`particles.condition_on_history`; `SearchConfig.history_cut`), and the support counts those.

  The head must read the memory alone (`ModelConfig.belief_inputs="memory"`): it then needs
  no e_{t-1}, which the root does not hold (and which does not exist at t = 0).
  """
  check_particle_head(net)
  particles_lib.check_count(num)
  if root.payload.memory is None:
    raise ValueError("with_belief_particles: the root has no outcome memory "
                     "(learned_root(..., memory=...)), which the belief head reads.")
  table = memory_lib.unpack(root.payload.memory)
  logits = net.apply(params, None, jnp.asarray(root.payload.obs, jnp.int32), table, root.step,
                     method=WorldModel.belief)
  batch = root.step.shape[0]
  draws = jax.vmap(lambda lg, k: particles_lib.draw(lg, k, num, net.config.belief_frame))(
      logits, jax.random.split(key, batch))
  mask = jnp.broadcast_to(particles_lib.all_mask(num), (batch, num // 32))
  if history is not None:
    obs, actions = history
    mask = jax.vmap(particles_lib.condition_on_history, in_axes=(0, 0, None, None, 0))(
        draws, mask, obs, actions, root.step)
  # The root's support: the distinct chemistries among the particles it keeps (the head's
  # belief, not the truth; `SearchConfig.max_backup_support` reads it).
  return root._replace(payload=root.payload._replace(mask=mask),
                       context=root.context._replace(particles=draws),
                       support=jax.vmap(particles_lib.distinct_count)(draws, mask))


def check_particle_head(net: WorldModel) -> None:
  c = net.config
  if not (c.belief_head and c.belief_inputs == "memory"):
    raise ValueError("belief particles need a belief head that reads the memory alone "
                     f"(ModelConfig.belief_head=True, belief_inputs='memory'; got belief_head="
                     f"{c.belief_head}, belief_inputs={c.belief_inputs!r}), e.g. the checkpoint "
                     "artifacts/cpu_world_model_icl_belief.")
