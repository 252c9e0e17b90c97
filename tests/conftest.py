"""Shared fixtures: paths to the dm_alchemy reference data and small rollout helpers."""

from __future__ import annotations

import json
import os

# The suite compiles many small programs and runs each briefly, so XLA's backend optimisations
# cost more than they save: off, a smoke-model training step compiles in 9 s instead of 20 s,
# and the suite's searches run about as fast. XLA CPU's MLIR fusion emitters are off too: its
# classic emitters compile the suite's programs in less than half the time (BUILD.md, "The test
# suite: timings"). Set here, before JAX starts, for every test process and the binaries they
# start (which inherit the environment). MBALCHEMY_TEST_XLA_OPTIMIZE=1 keeps XLA's defaults,
# e.g. to check a figure made under them.
if os.environ.get("MBALCHEMY_TEST_XLA_OPTIMIZE") != "1":
  for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
      os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

# One persistent compilation cache for the whole run, shared by the pytest workers and every
# binary they start: the same programs (a smoke model's initialisers dispatched op by op, its
# training step, the searches) are otherwise compiled again in each process. Fresh for each run
# (CI starts cold either way), removed at the end by the process that made it.
if os.environ.get("MBALCHEMY_TEST_JAX_CACHE", "1") == "1" and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  import tempfile  # pylint: disable=g-import-not-at-top
  os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mbalchemy-test-jax-cache-")
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
  os.environ["MBALCHEMY_TEST_JAX_CACHE_OWNER"] = str(os.getpid())

import jax  # pylint: disable=wrong-import-position
import numpy as np
import pytest

from mbalchemy import env as aenv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.environ.get("MBALCHEMY_FIXTURES", os.path.join(ROOT, "..", "shared", "fixtures"))
L_EVAL = "perceptual_mapping_randomized_with_random_bottleneck"
L_ROT = "perceptual_mapping_randomized_with_rotation_and_random_bottleneck"


def pytest_collection_modifyitems(config, items):
  """Tests marked slow run first (order otherwise kept): pytest-xdist hands out the rest, all
  short, as workers free up, so the workers finish together."""
  del config
  items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def pytest_unconfigure(config):
  """The run's compilation cache goes with the process that made it."""
  del config
  if os.environ.get("MBALCHEMY_TEST_JAX_CACHE_OWNER") == str(os.getpid()):
    import shutil  # pylint: disable=g-import-not-at-top
    shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


@pytest.fixture(scope="session")
def launch():
  """`launch(argv, env=None)`: runs `python argv...` in a fresh process forked from one that has
  imported JAX and the package (tests/binary_launcher.py); returncode, stdout, stderr."""
  from tests.binary_launcher import Launcher  # pylint: disable=import-outside-toplevel
  with Launcher(cwd=ROOT) as launcher:
    yield launcher


def fast_compile_env(num_devices: int | None = None, **overrides) -> dict:
  """`os.environ` for a subprocess that runs a binary or a script on a few episodes: the test
  processes' XLA flags (backend optimisations off, set above; for tests that check the plumbing,
  or compare runs made under the same flags, never figures made under others); with
  `num_devices`, that many XLA CPU devices."""
  env = dict(os.environ, **overrides)
  flags = [f for f in env.get("XLA_FLAGS", "").split()
           if not f.startswith("--xla_force_host_platform_device_count")]
  if num_devices is not None:
    flags.append(f"--xla_force_host_platform_device_count={num_devices}")
    env["JAX_PLATFORMS"] = "cpu"
  env["XLA_FLAGS"] = " ".join(flags)
  return env


def load_fixture(name: str) -> dict:
  path = os.path.join(FIXTURES, name)
  if not os.path.exists(path):
    pytest.fail(f"reference fixture missing: {path} (set MBALCHEMY_FIXTURES)")
  with open(path) as f:
    return json.load(f)


def items_from_trials(trials) -> aenv.Items:
  return aenv.Items(stones=np.array([t["stones"] for t in trials], np.int32),
                    potions=np.array([t["potions"] for t in trials], np.int32))


def random_history(level: str, num_episodes: int, seed: int):
  """Uniform-random rollouts with every state: (states [T+1, B], obs [T+1, B, 39],
  actions [T, B], rewards [T, B], dones [T, B], infos)."""
  params = aenv.make_params(level)

  @jax.jit
  def run(key):
    k_reset, k_act = jax.random.split(key)
    obs0, s0 = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(k_reset, num_episodes), params)
    actions = jax.random.randint(k_act, (aenv.EPISODE_LENGTH, num_episodes), 0, params.num_actions)

    def body(s, a):
      o, s, r, d, info = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))(None, s, a, params)
      return s, (s, o, r, d, info)

    _, (states, obs, rewards, dones, infos) = jax.lax.scan(body, s0, actions)
    cat = lambda first, rest: jax.numpy.concatenate([first[None], rest])
    return jax.tree.map(cat, s0, states), cat(obs0, obs), actions, rewards, dones, infos

  return jax.device_get(run(jax.random.key(seed)))


def assert_trained_params_close(a, b, lr: float, steps: int, rtol: float, atol: float = 1e-6):
  """Two trainings' parameters equal to float rounding (`rtol`, `atol`), but for the attention
  keys' bias: it adds the same q.b to every logit of a query, which the softmax cancels, so its
  gradient is rounding noise, which Adam rescales to a step of up to the learning rate either
  way; only that bound (2 lr per step) holds for it."""
  for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
    name = jax.tree_util.keystr(path)
    if name.endswith("['key']['bias']"):
      assert np.abs(np.asarray(y) - np.asarray(x)).max() <= 2 * lr * steps, name
    else:
      np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=rtol, atol=atol, err_msg=name)
