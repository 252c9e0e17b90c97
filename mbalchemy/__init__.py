"""mbalchemy: model-based meta-RL on symbolic Alchemy in JAX.

Subpackages: `env` (pure-JAX simulator), `agents` (policies, rollouts, sweeps),
`data` (trajectories by episode index), `model` (Transformer world model),
`search` (stochastic tree search), `train` (world-model training).
"""

from mbalchemy import agents, data, env, model, search, train

__version__ = "0.1.0"
__all__ = ["agents", "data", "env", "model", "search", "train", "__version__"]
