"""Shared by the CLI tests: tiny D4RL-layout files and subprocess runs."""

import os
import subprocess
import sys

import h5py
import numpy as np


def write_d4rl_file(path, n=300, obs_dim=11, act_dim=3, seed=0):
  """Random transitions in D4RL's HDF5 layout, a terminal every 50 rows."""
  rng = np.random.default_rng(seed)
  with h5py.File(path, 'w') as f:
    f['observations'] = rng.normal(size=(n, obs_dim)).astype(np.float32)
    f['actions'] = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    f['rewards'] = rng.normal(size=n).astype(np.float32)
    terminals = np.zeros(n, bool)
    terminals[::50] = True
    f['terminals'] = terminals
    f['timeouts'] = np.zeros(n, bool)


# Tiny training runs in subprocesses spend most of their time in XLA's CPU
# backend optimiser: at level 0 a tiny CLI run takes 35 s instead of 72 s.
# Runs compared bit for bit are all compiled this way, so no assertion
# changes; rollouts get slower (MJX hopper ~25x), so the evaluator and data
# tests, which step long episodes, keep the default.
FAST_COMPILE_XLA_FLAG = '--xla_backend_optimization_level=0'


def subprocess_env(cwd=None, env_extra=None):
  """CPU-only environment for a CLI subprocess that compiles fast; XLA_FLAGS
  in env_extra (e.g. a forced device count) are kept alongside."""
  env = dict(os.environ, JAX_PLATFORMS='cpu')
  if cwd is not None:
    env['IMEXBC_DATA'] = str(cwd / 'data')
  env.update(env_extra or {})
  env['XLA_FLAGS'] = f"{env.get('XLA_FLAGS', '')} {FAST_COMPILE_XLA_FLAG}".strip()
  return env


def run_module(module, args, cwd, env_extra=None, timeout=600):
  """``python -m module args`` on the CPU with a private dataset cache."""
  env = subprocess_env(cwd, env_extra)
  return subprocess.run([sys.executable, '-m', module, *args], cwd=cwd,
                        env=env, capture_output=True, text=True,
                        timeout=timeout)


def error_line(result, prog='imexbc-train'):
  """The one '<prog>: error:' line of stderr (asserts there is exactly one)."""
  lines = [l for l in result.stderr.splitlines() if f'{prog}: error:' in l]
  assert len(lines) == 1, result.stderr[-2000:]
  return lines[0]
