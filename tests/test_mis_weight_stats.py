"""experiments/mis_weight_stats.py on a tiny ExBC run: its weight statistics
against eq. 14 in NumPy over the value heads applied one by one, and one
error line for a workdir that holds no ExBC run."""

import json
import os
import re
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

from imexbc_jax import networks
from imexbc_jax import policy
from imexbc_jax.data import d4rl

import cli_helpers

SCRIPT = os.path.join(os.path.dirname(__file__), '..', 'experiments',
                      'mis_weight_stats.py')
TINY = ['--seeds=2', '--steps=20', '--chunk_steps=10', '--eval_every=20',
        '--eval_episodes=2', '--ensemble_size=2', '--topk=1',
        '--hidden_dims=16,16', '--batch_size=32', '--mis_heads=3']


def _script(args, cwd):
  return subprocess.run([sys.executable, SCRIPT, *args], cwd=cwd,
                        env=cli_helpers.subprocess_env(cwd),
                        capture_output=True, text=True, timeout=600)


def _error_lines(result):
  return [l for l in result.stderr.splitlines() if 'error:' in l]


def test_statistics_match_the_papers_weights(tmp_path):
  data_file = tmp_path / 'maze-tiny.hdf5'
  # Normal rewards, so about half the rows are rewarded and A/alpha often
  # passes the cap, as on a maze's goal rows.
  cli_helpers.write_d4rl_file(data_file, n=2000, obs_dim=4, act_dim=2)
  workdir = tmp_path / 'exbc'
  trained = cli_helpers.run_module(
      'imexbc_jax.cli', [f'--dataset={data_file}', '--env=maze2d-umaze',
                         '--algo=exbc', *TINY, f'--workdir={workdir}'],
      tmp_path)
  assert trained.returncode == 0, trained.stderr[-3000:]
  result = _script([f'--workdir={workdir}', '--rows=5000'], tmp_path)
  assert result.returncode == 0, result.stderr[-3000:]
  rows = re.findall(r'^\| (\d+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| '
                    r'([\d.]+) \|$', result.stdout, re.M)
  assert [int(r[0]) for r in rows] == [0, 1], result.stdout

  run = policy.load_run(str(workdir))
  config = run.algorithm.config
  data = d4rl.load_d4rl(data_file)  # 2000 rows: --rows=5000 takes them all
  r = np.asarray(data.rewards, np.float64)
  d = np.asarray(data.dones, np.float64)
  head = networks.StateScalar(config.hidden_dims)
  for seed, row in enumerate(rows):
    w_heads = []
    for k in range(config.mis_heads):
      params = jax.tree_util.tree_map(lambda x: x[seed, k],  # pylint: disable=cell-var-from-loop
                                      run.states.value_params)
      v = np.asarray(head.apply(params, data.observations), np.float64)
      v_next = np.asarray(head.apply(params, data.next_observations),
                          np.float64)
      adv = r + config.gamma * (1 - d) * v_next - v
      w_heads.append(np.exp(np.minimum(adv / config.dice_alpha - 1,
                                       config.max_weight_exponent)))
    w = np.mean(w_heads, axis=0)
    # The cap binds: some rows have every head at exp(max_exponent).
    assert w.max() == pytest.approx(np.exp(config.max_weight_exponent),
                                    rel=1e-5)
    heaviest = np.sort(w)[::-1][:len(w) // 100]
    expected = [w.mean(), w[r > 0].sum() / w.sum(), heaviest.sum() / w.sum(),
                w.sum() ** 2 / (w ** 2).sum() / len(w)]
    np.testing.assert_allclose([float(x) for x in row[1:]], expected,
                               rtol=2e-3, atol=1e-4)


def test_a_workdir_without_an_exbc_run_is_one_error_line(tmp_path):
  nothing = _script([f'--workdir={tmp_path}'], tmp_path)
  assert nothing.returncode == 1 and '| seed |' not in nothing.stdout
  errors = _error_lines(nothing)
  assert len(errors) == 1 and 'no run of imexbc-train' in errors[0], (
      nothing.stderr)
  # Another method's run is refused before its checkpoint is read.
  (tmp_path / 'config.json').write_text(json.dumps({'algo': 'imbc'}))
  other = _script([f'--workdir={tmp_path}'], tmp_path)
  assert other.returncode == 1 and '| seed |' not in other.stdout
  errors = _error_lines(other)
  assert len(errors) == 1 and 'only in --algo=exbc' in errors[0], other.stderr


def test_run_dataset_reads_the_runs_file_else_its_dataset_name(tmp_path):
  """policy.run_dataset, which both diagnostics scripts use to reload a run's
  data: the file the run read while it exists, its --dataset once it is gone,
  each as the algorithm prepared it for training."""
  read, named = tmp_path / 'read.hdf5', tmp_path / 'named.hdf5'
  cli_helpers.write_d4rl_file(read, n=100, obs_dim=4, act_dim=2, seed=1)
  cli_helpers.write_d4rl_file(named, n=150, obs_dim=4, act_dim=2, seed=2)
  shifted = types.SimpleNamespace(prepare_dataset=lambda d: d.replace(
      observations=d.observations + 1.0))
  run = policy.LoadedRun(
      config=dict(dataset_path=str(read), dataset=str(named),
                  task='maze2d-umaze'),
      algorithm=shifted, step=0, actor_params=None, obs_dim=4, act_dim=2,
      states=None)
  np.testing.assert_array_equal(policy.run_dataset(run).observations,
                                d4rl.load_d4rl(read).observations + 1.0)
  os.remove(read)
  np.testing.assert_array_equal(policy.run_dataset(run).observations,
                                d4rl.load_d4rl(named).observations + 1.0)
