"""Shared by the CLI tests: tiny D4RL-layout files and subprocess runs."""

import json
import os
import pathlib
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


# Environment read when JAX is imported, so the one interpreter that runs every
# case of run_module_cases must already have it.
_IMPORT_TIME_ENV = ('JAX_', 'XLA_FLAGS')


def run_module_cases(module, cases, tmp_dir, timeout=600):
  """Like run_module for each (args, cwd, env_extra) of ``cases``, as one
  interpreter that forks a fresh child per case (tests/cli_case_runner.py);
  returns one CompletedProcess per case, in order."""
  tmp_dir = pathlib.Path(tmp_dir)
  specs, envs = [], []
  for i, (args, cwd, env_extra) in enumerate(cases):
    env = subprocess_env(cwd, env_extra)
    envs.append({k: v for k, v in env.items()
                 if k.startswith(_IMPORT_TIME_ENV)})
    specs.append({'args': list(args), 'env': env, 'cwd': str(cwd),
                  **{name: str(tmp_dir / f'case{i}.{name}')
                     for name in ('stdout', 'stderr', 'returncode')}})
  if any(e != envs[0] for e in envs):
    raise ValueError('cases differ in JAX_*/XLA_FLAGS; run them apart')
  cases_path = tmp_dir / 'cases.json'
  cases_path.write_text(json.dumps(specs))
  runner = pathlib.Path(__file__).with_name('cli_case_runner.py')
  done = subprocess.run([sys.executable, str(runner), module, str(cases_path)],
                        env=specs[0]['env'], capture_output=True, text=True,
                        timeout=timeout, check=False)
  results = []
  for spec in specs:
    code_path = pathlib.Path(spec['returncode'])
    if not code_path.exists():
      raise RuntimeError('cli_case_runner stopped before case '
                         f"{spec['args']}: {done.stderr[-3000:]}")
    results.append(subprocess.CompletedProcess(
        [module, *spec['args']], int(code_path.read_text()),
        pathlib.Path(spec['stdout']).read_text(),
        pathlib.Path(spec['stderr']).read_text()))
  return results
