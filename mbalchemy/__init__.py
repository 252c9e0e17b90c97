"""mbalchemy: model-based meta-RL on symbolic Alchemy in JAX.

Subpackages: `env` (pure-JAX simulator), `agents` (policies and rollouts),
`data`, `model` (Transformer world model), `search` (stochastic tree search),
`train`.
"""

from mbalchemy import agents, env

__version__ = "0.1.0"
__all__ = ["agents", "env", "__version__"]
