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


def run_module(module, args, cwd, env_extra=None, timeout=600):
  """``python -m module args`` on the CPU with a private dataset cache."""
  env = dict(os.environ, IMEXBC_DATA=str(cwd / 'data'), JAX_PLATFORMS='cpu')
  env.update(env_extra or {})
  return subprocess.run([sys.executable, '-m', module, *args], cwd=cwd,
                        env=env, capture_output=True, text=True,
                        timeout=timeout)


def error_line(result, prog='imexbc-train'):
  """The one '<prog>: error:' line of stderr (asserts there is exactly one)."""
  lines = [l for l in result.stderr.splitlines() if f'{prog}: error:' in l]
  assert len(lines) == 1, result.stderr[-2000:]
  return lines[0]
