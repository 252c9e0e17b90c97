"""World-model training configs. Presets: paper | cpu | cpu_icl | cpu_icl_value | smoke.

  python experiments/train_world_model.py --config=configs/world_model.py:cpu --workdir=runs/cpu
  ... --config.train.batch_size=64   # any field can be overridden
"""

import ml_collections

PRESETS = ("paper", "cpu", "cpu_icl", "cpu_icl_value", "cpu_icl_belief", "smoke")


def get_config(preset: str = "smoke") -> ml_collections.ConfigDict:
  if preset not in PRESETS:
    raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
  c = ml_collections.ConfigDict()
  c.preset = preset
  # Architecture (paper Table 3); see mbalchemy.model.ModelConfig.
  c.model = ml_collections.ConfigDict(dict(
      backbone="transformer", obs_head="gru+linear", num_layers=3, d_model=256, num_heads=4,
      mlp_dim=256, dropout_rate=0.1, layer_norm="post", action_features=False,
      outcome_memory=False, copy_edit_head=False, head_mlp_dim=512, gru_hidden=32, rnn_layers=3,
      rnn_dim=512, dtype="float32", value_head=False, belief_head=False, belief_frame="latent",
      belief_inputs="all", value_hidden=256,
      value_discount=0.99))
  c.data = ml_collections.ConfigDict(dict(
      seed=0, level="perceptual_mapping_randomized_with_random_bottleneck",
      num_episodes=1_000_000, source="generate", files_dir=""))
  c.train = ml_collections.ConfigDict(dict(
      seed=0, batch_size=250, num_steps=750_000, learning_rate=1e-4, warmup_steps=0, decay_steps=0,
      grad_clip=0.0,
      log_every=100, eval_every=10_000, eval_episodes=1000, eval_batch_size=50,
      checkpoint_every=5_000, keep_checkpoints=3,
      # Episodes per gradient-accumulation micro-batch: -1 auto (<= 25 on CPU, where a smaller
      # working set stays in cache; the whole batch on accelerators), 0 whole batch, or a size.
      microbatch_size=-1,
      # A run that starts from another run's latest parameters (e.g. a trained world model under
      # new heads), which of them train ("all" | "heads": the value and belief heads alone), and
      # the heads' loss weight when all train.
      init_from="", trainable="all", value_weight=1.0))
  if preset in ("cpu", "cpu_icl", "cpu_icl_value", "cpu_icl_belief"):
    # About one hour on 2 CPU cores (run with two XLA CPU devices, BUILD.md): the paper's depth
    # and heads (GRU hidden 32) on a narrower Transformer with pre-LN, small batches, a higher
    # learning rate with warmup and a linear cool-down over the last 2,000 steps, and no
    # dropout (a run sees < 1/10 of the 10^6 episodes once, so there is nothing to regularise;
    # dropout 0.1 cost the 64-wide model 0.4 nats of training loss). Preset v3: reaches v2's
    # entropy (post-LN, 11,000 steps, ~2 h 10 min) to 0.012 nats in 6,000 steps. History: BUILD.md.
    c.model.update(num_layers=3, d_model=128, num_heads=4, mlp_dim=256, head_mlp_dim=256,
                   dropout_rate=0.0, layer_norm="pre")
    c.train.update(batch_size=16, num_steps=6_000, learning_rate=1e-3, warmup_steps=500,
                   decay_steps=2_000, grad_clip=1.0, log_every=50, eval_every=1_000,
                   eval_episodes=200, checkpoint_every=500)
    if preset in ("cpu_icl", "cpu_icl_value", "cpu_icl_belief"):
      # cpu + the inputs that make the in-context inference learnable on 2 cores (BUILD.md,
      # the outcome-memory probes of 2026-12-15): the outcome memory (what each potion colour did to each perceived stone
      # so far, `mbalchemy.model.memory`), the items a_t selects in the token, and the
      # copy-and-edit observation head. Every path supports them, the planner included.
      c.model.update(outcome_memory=True, copy_edit_head=True, action_features=True)
    if preset == "cpu_icl_value":
      # The committed cpu_icl model, frozen, under two heads for the search's leaf values: a
      # value head regressed on the revealed value of every state (`mbalchemy.model.value`,
      # leaf_value="learned") and a belief head, a learned posterior over the chemistry whose
      # draws are priced by the exact trial optimum (`mbalchemy.model.belief`, "revealed").
      c.model.update(value_head=True, belief_head=True)
      c.train.update(init_from="artifacts/cpu_world_model_icl", trainable="heads",
                     batch_size=16, num_steps=1_500, learning_rate=1e-3, warmup_steps=100,
                     decay_steps=500, eval_every=500, checkpoint_every=250,
                     keep_checkpoints=1)
    if preset == "cpu_icl_belief":
      # The committed cpu_icl model, frozen, under a belief head alone that reads the outcome
      # memory and the observation (no e_t, so the step never runs the Transformer: XLA drops
      # it) and predicts the chemistry in perceived coordinates, where a dip's outcome names
      # its factors directly (BUILD.md, the belief-head probes of 2026-12-17).
      c.model.update(belief_head=True, belief_frame="perceived", belief_inputs="memory",
                     value_hidden=512)
      c.train.update(init_from="artifacts/cpu_world_model_icl", trainable="heads",
                     batch_size=16, num_steps=2_500, learning_rate=1e-3, warmup_steps=100,
                     decay_steps=500, eval_every=500, checkpoint_every=250,
                     keep_checkpoints=1)
  elif preset == "smoke":
    # Seconds: for tests and the demo pipeline.
    c.model.update(num_layers=1, d_model=32, num_heads=2, mlp_dim=64, head_mlp_dim=64, gru_hidden=16,
                   dropout_rate=0.0)
    c.data.num_episodes = 2_000
    c.train.update(batch_size=8, num_steps=60, learning_rate=1e-3, log_every=10, eval_every=60,
                   eval_episodes=20, eval_batch_size=10, checkpoint_every=20, keep_checkpoints=2)
  return c
