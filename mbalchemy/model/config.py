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
POSITIONS = ("sinusoidal", "none")
DTYPES = ("float32", "bfloat16")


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
    positions: "sinusoidal" (paper) or "none" (no position encoding: a causal
      Transformer still tells positions apart through its mask).
    scale_embeddings: multiplies the token embeddings by sqrt(d_model) before the
      positions are added (Vaswani et al. §3.4), so that a token's content
      outweighs its position encoding from the start.
    rnn_layers: layers of the GRU backbone (ablation: 3).
    rnn_dim: width of the GRU backbone (ablation: 512); e_t has this width.
    head_mlp_dim: hidden width of the one-layer reward and observation MLPs.
    gru_hidden: hidden state size of the observation-head GRU (paper 32; 64 in
      the "gru"-only ablation).
    dtype: compute dtype of dense layers and attention ("float32" or
      "bfloat16"); parameters, softmaxes and logits stay float32.
    token_shift: adds Dense(x_{t-1}) to each token embedding x_t (x_{-1} = 0), a
      width-2 causal convolution before the Transformer (RWKV's "token shift",
      Primer's depthwise convolution; not in the paper). A token then sees the
      previous step's observation and action without an attention hop. Training
      and full-sequence evaluation only: the single-token `step` paths (the KV
      cache, the planner's tree) refuse it.
    action_features: adds Dense(the one-hot features of the stone and the potion
      that a_t selects, and its kind) to token t (`mbalchemy.model.selection`; not
      in the paper). Every path supports it, the planner included.
    transition_features: adds Dense(transition t-1: a_{t-1}'s selection from
      o_{t-1} and that stone's features in o_t) to token t (`selection`; not in
      the paper). Full-sequence paths only, like `token_shift`.
    trial_clock: adds a learned embedding of the step within the trial (t mod 20)
      to e_t, after the backbone (Transformer only; not in the paper). The heads
      then know exactly when the next observation starts a new trial, even with
      `positions="none"`.
    chemistry_probe: adds a linear probe of the hidden chemistry on e_t (a
      training-only auxiliary loss, `mbalchemy.model.probe`; not in the paper).
      It adds parameters but changes no prediction.
  """

  backbone: str = "transformer"
  obs_head: str = "gru+linear"
  num_layers: int = 3
  d_model: int = 256
  num_heads: int = 4
  mlp_dim: int = 256
  dropout_rate: float = 0.1
  layer_norm: str = "post"
  positions: str = "sinusoidal"
  scale_embeddings: bool = False
  rnn_layers: int = 3
  rnn_dim: int = 512
  head_mlp_dim: int = 512
  gru_hidden: int = 32
  dtype: str = "float32"
  token_shift: bool = False
  action_features: bool = False
  transition_features: bool = False
  trial_clock: bool = False
  chemistry_probe: bool = False

  def __post_init__(self):
    def choice(name, options):
      value = getattr(self, name)
      if value not in options:
        raise ValueError(f"ModelConfig.{name}={value!r}: expected one of {options}")

    choice("backbone", BACKBONES)
    choice("obs_head", OBS_HEADS)
    choice("layer_norm", LAYER_NORMS)
    choice("positions", POSITIONS)
    choice("dtype", DTYPES)
    for name in ("num_layers", "d_model", "num_heads", "mlp_dim", "rnn_layers", "rnn_dim",
                 "head_mlp_dim", "gru_hidden"):
      value = getattr(self, name)
      if not isinstance(value, int) or value < 1:
        raise ValueError(f"ModelConfig.{name}={value!r}: expected a positive int")
    if self.d_model % self.num_heads:
      raise ValueError(f"ModelConfig.d_model={self.d_model} is not divisible by "
                       f"num_heads={self.num_heads}")
    if self.d_model % 2:
      raise ValueError(f"ModelConfig.d_model={self.d_model} must be even (sinusoidal positions)")
    for name in ("scale_embeddings", "token_shift", "action_features", "transition_features",
                 "trial_clock", "chemistry_probe"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"ModelConfig.{name}={getattr(self, name)!r}: expected a bool")
    if self.token_shift and self.backbone != "transformer":
      raise ValueError(f"ModelConfig.token_shift=True with backbone={self.backbone!r}: the token "
                       "shift is a Transformer option (a recurrent backbone sees x_{t-1} already)")
    if self.trial_clock and self.backbone != "transformer":
      raise ValueError(f"ModelConfig.trial_clock=True with backbone={self.backbone!r}: the clock "
                       "is a Transformer option (rnn_step does not see positions)")
    if not 0.0 <= self.dropout_rate < 1.0:
      raise ValueError(f"ModelConfig.dropout_rate={self.dropout_rate}: expected in [0, 1)")

  @property
  def head_dim(self) -> int:
    return self.d_model // self.num_heads

  @property
  def full_sequence_switches(self) -> tuple[str, ...]:
    """The switches that are on and need token t-1 inside token t's embedding: the single-token
    paths (`WorldModel.step`, `rnn_step`, the planner's tree) refuse a config with any."""
    return tuple(name for name in ("token_shift", "transition_features") if getattr(self, name))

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
