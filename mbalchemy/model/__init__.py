"""World model of Pinon et al. 2022: categorical encoding, a causal Transformer
(or GRU) backbone with a reward head and an autoregressive GRU+linear
observation head, and a pure inference API for planning.

Typical use:

    from mbalchemy import model as wm
    net = wm.WorldModel(wm.ModelConfig())
    params = wm.init_params(net, key)
    loss = wm.sequence_nll(net, params, obs, rewards, actions, dropout_key=k).total.mean()
    e, cache = wm.append(net, params, wm.init_cache(net, B, 201), o_t, r_t, a_t)
    next_obs_ids, next_reward_ids = wm.sample_next(net, params, key, e[0], 16)

`wm.conditioning` holds the three inputs that are not in the paper (action features, outcome
memory, copy-and-edit head) and the one place where the world model reads them.
`wm.bayes` is the exact Bayesian predictor (posterior over every chemistry of a level): the
entropy floor the learned model is measured against.
"""

from mbalchemy.model import bayes
from mbalchemy.model import conditioning
from mbalchemy.model import memory
from mbalchemy.model.config import BACKBONES, LAYER_NORMS, OBS_HEADS, ModelConfig
from mbalchemy.model.encoding import (
    MAX_VOCAB,
    NUM_REWARDS,
    OBS_OFFSETS,
    OBS_VALUES,
    OBS_VOCAB_MASK,
    OBS_VOCAB_SIZES,
    OBS_VOCAB_TOTAL,
    OBS_VOCABS,
    REWARD_VALUES,
    ZERO_REWARD_ID,
    check_actions,
    check_obs_ids,
    check_reward_ids,
    decode_obs,
    decode_reward,
    encode_obs,
    encode_obs_checked,
    encode_reward,
    encode_reward_checked,
    obs_ids_valid,
)
from mbalchemy.model.cache import (
    Cache,
    KVCache,
    RNNCache,
    append,
    cache_context,
    head_context,
    init_cache,
    prefill,
)
from mbalchemy.model.inference import (
    SequenceNLL,
    apply,
    encode,
    init_params,
    log_prob,
    nll_from_logits,
    sample_next,
    sequence_nll,
    sequence_nll_and_values,
    step,
)
from mbalchemy.model.layers import sinusoidal_positions
from mbalchemy.model import belief
from mbalchemy.model import value
from mbalchemy.model.world_model import WorldModel

__all__ = [
    "BACKBONES",
    "Cache",
    "KVCache",
    "LAYER_NORMS",
    "MAX_VOCAB",
    "ModelConfig",
    "NUM_REWARDS",
    "OBS_HEADS",
    "OBS_OFFSETS",
    "OBS_VALUES",
    "OBS_VOCABS",
    "OBS_VOCAB_MASK",
    "OBS_VOCAB_SIZES",
    "OBS_VOCAB_TOTAL",
    "REWARD_VALUES",
    "RNNCache",
    "SequenceNLL",
    "WorldModel",
    "ZERO_REWARD_ID",
    "append",
    "apply",
    "bayes",
    "cache_context",
    "conditioning",
    "check_actions",
    "check_obs_ids",
    "check_reward_ids",
    "decode_obs",
    "decode_reward",
    "encode",
    "encode_obs",
    "encode_obs_checked",
    "encode_reward",
    "encode_reward_checked",
    "head_context",
    "init_cache",
    "init_params",
    "log_prob",
    "memory",
    "nll_from_logits",
    "obs_ids_valid",
    "prefill",
    "sample_next",
    "sequence_nll",
    "sequence_nll_and_values",
    "sinusoidal_positions",
    "step",
]
