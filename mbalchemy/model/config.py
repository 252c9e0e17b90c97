"""Hyperparameters of the world model (paper Table 3 and the Table 2 ablations).

Only architecture sizes and switches live here; optimiser, batch and data
settings belong to the training configs, which hold a `ModelConfig` (or build
one with `ModelConfig.from_dict`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

BACKBONES = ("transformer", "gru")
OBS_HEADS = ("gru+linear", "linear", "gru")
LAYER_NORMS = ("post", "pre")
DTYPES = ("float32", "bfloat16")
BELIEF_FRAMES = ("latent", "perceived")
BELIEF_INPUTS = ("all", "memory")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """World-model architecture. Defaults are the paper's values.

  Attributes:
    backbone: "transformer" (paper) or "gru" (ablation: a stack of GRUs).
    obs_head: "gru+linear" (paper), "linear" (no GRU: dimensions independent
      given e_t) or "gru" (no direct per-dimension linear layer).
    num_layers: Transformer encoder layers.
    d_model: width of tokens and of the Transformer residual stream.
    num_heads: attention heads (d_model must be divisible by it).
    mlp_dim: hidden width of the Transformer layer's feed-forward block.
    dropout_rate: dropout on the input tokens, the attention weights, the
      feed-forward hidden layer and both residual branches (as PyTorch's
      `nn.TransformerEncoderLayer`); also between GRU-backbone layers.
    layer_norm: "post" (LayerNorm after each residual add, as in Vaswani et
      al. and PyTorch's default, the paper's likely setting) or "pre" (LayerNorm
      on each branch input plus a final LayerNorm).
    rnn_layers: layers of the GRU backbone (ablation: 3).
    rnn_dim: width of the GRU backbone (ablation: 512); e_t has this width.
    head_mlp_dim: hidden width of the one-layer reward and observation MLPs.
    gru_hidden: hidden state size of the observation-head GRU (paper 32; 64 in
      the "gru"-only ablation).
    dtype: compute dtype of dense layers and attention ("float32" or
      "bfloat16"); parameters, softmaxes and logits stay float32.
    action_features: adds Dense(the one-hot features of the stone and the potion
      that a_t selects, and its kind) to token t (`mbalchemy.model.selection`; not
      in the paper). Every path supports it, the planner included.
    outcome_memory: gives token t the outcome memory (`mbalchemy.model.memory`: what each
      potion colour did to each perceived stone so far, the reward indicator seen on each
      perceived stone, and their reads keyed on a_t), a causal table written by fixed rules;
      not in the paper. The single-token paths carry the table as state.
    copy_edit_head: the observation head's GRU also reads, at dimension i, the current value
      o_t[i], whether dimension i belongs to the stone or the potion that a_t selects, and
      (with `outcome_memory`) the recorded outcome of that dip for the stone's features and,
      at each stone's reward indicator, the indicator recorded for the features just drawn
      for it; the head then only has to learn what changes (not in the paper).
    value_head: adds `mbalchemy.model.value.ValueHead`, the estimated value of the rest of the
      trial if the chemistry were revealed (trained on `optimum.trial_value` targets; the
      search's `leaf_value="learned"`; not in the paper).
    belief_head: adds `mbalchemy.model.belief.BeliefHead`, a learned posterior over the
      chemistry (four factored softmaxes trained on the true chemistry), whose draws give the
      learned model's leaves their revealed values (`leaf_value="revealed"`; not in the paper).
    belief_frame: the coordinates of the belief head's four factors: "latent" (the chemistry's
      own indices, `belief.chemistry_factors`) or "perceived" (the potion map's signs and the
      graph expressed in the stones' perceived coordinates, `belief.in_frame`: what a dip
      shows directly; the same 41,856 chemistries, one to one).
    belief_inputs: what the belief head reads: "all" (e_t, o_{t+1}, the memory after o_{t+1}
      and the steps left, as the value head) or "memory" (the same without e_t: a function of
      the outcome memory and the observation alone, which trains without the Transformer).
    value_hidden: width of the value and belief heads' two hidden layers.
    value_discount: the discount of its targets (the search's gamma must equal it).
  """

  backbone: str = "transformer"
  obs_head: str = "gru+linear"
  num_layers: int = 3
  d_model: int = 256
  num_heads: int = 4
  mlp_dim: int = 256
  dropout_rate: float = 0.1
  layer_norm: str = "post"
  rnn_layers: int = 3
  rnn_dim: int = 512
  head_mlp_dim: int = 512
  gru_hidden: int = 32
  dtype: str = "float32"
  action_features: bool = False
  outcome_memory: bool = False
  copy_edit_head: bool = False
  value_head: bool = False
  belief_head: bool = False
  belief_frame: str = "latent"
  belief_inputs: str = "all"
  value_hidden: int = 256
  value_discount: float = 0.99

  def __post_init__(self):
    def choice(name, options):
      value = getattr(self, name)
      if value not in options:
        raise ValueError(f"ModelConfig.{name}={value!r}: expected one of {options}")

    choice("backbone", BACKBONES)
    choice("obs_head", OBS_HEADS)
    choice("layer_norm", LAYER_NORMS)
    choice("dtype", DTYPES)
    choice("belief_frame", BELIEF_FRAMES)
    choice("belief_inputs", BELIEF_INPUTS)
    if self.belief_inputs == "memory" and self.belief_head and not self.outcome_memory:
      raise ValueError("ModelConfig.belief_inputs='memory' reads the outcome memory: it needs "
                       "outcome_memory=True")
    for name in ("num_layers", "d_model", "num_heads", "mlp_dim", "rnn_layers", "rnn_dim",
                 "head_mlp_dim", "gru_hidden", "value_hidden"):
      value = getattr(self, name)
      if not isinstance(value, int) or value < 1:
        raise ValueError(f"ModelConfig.{name}={value!r}: expected a positive int")
    if self.d_model % self.num_heads:
      raise ValueError(f"ModelConfig.d_model={self.d_model} is not divisible by "
                       f"num_heads={self.num_heads}")
    if self.d_model % 2:
      raise ValueError(f"ModelConfig.d_model={self.d_model} must be even (sinusoidal positions)")
    if not 0.0 <= self.value_discount <= 1.0:
      raise ValueError(f"ModelConfig.value_discount={self.value_discount!r}: expected in [0, 1]")
    for name in ("action_features", "outcome_memory", "copy_edit_head", "value_head",
                 "belief_head"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r}: expected a bool")
    if self.copy_edit_head and self.obs_head == "linear":
      raise ValueError("ModelConfig.copy_edit_head=True needs an observation head with a GRU "
                       f"(obs_head 'gru+linear' or 'gru'), got obs_head={self.obs_head!r}")
    if not 0.0 <= self.dropout_rate < 1.0:
      raise ValueError(f"ModelConfig.dropout_rate={self.dropout_rate}: expected in [0, 1)")

  @property
  def head_dim(self) -> int:
    return self.d_model // self.num_heads

  @property
  def embed_dim(self) -> int:
    """Width of e_t (and of the input tokens)."""
    return self.d_model if self.backbone == "transformer" else self.rnn_dim

  @property
  def token_kv_shape(self) -> tuple[int, int, int, int]:
    """Shape of one token's keys and values: [num_layers, 2 (K, V), num_heads, head_dim]."""
    return (self.num_layers, 2, self.num_heads, self.head_dim)

  def token_kv_bytes(self) -> int:
    """Bytes of one token's K/V (what a planner tree node stores)."""
    n = 1
    for s in self.token_kv_shape:
      n *= s
    return n * (4 if self.dtype == "float32" else 2)

  def replace(self, **changes) -> "ModelConfig":
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
    """From a dict or ml_collections.ConfigDict; unknown keys are an error."""
    d = dict(d.to_dict() if hasattr(d, "to_dict") else d)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
      raise ValueError(f"unknown ModelConfig keys {unknown}; expected a subset of {sorted(known)}")
    return cls(**d)
