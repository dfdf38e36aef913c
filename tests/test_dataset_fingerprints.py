"""experiments/dataset_fingerprints.py: the fingerprint a run records, a
changed row changes it, and a bad file is one error line."""

import os
import subprocess
import sys

import h5py

from cli_helpers import error_line, subprocess_env, write_d4rl_file
from imexbc_jax import checkpoint
from imexbc_jax.data import registry

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(
    __file__))), 'experiments', 'dataset_fingerprints.py')


def _run(paths, cwd):
  return subprocess.run([sys.executable, SCRIPT, '--env=hopper',
                         '--datasets=' + ','.join(map(str, paths))],
                        env=subprocess_env(cwd), capture_output=True,
                        text=True, timeout=300)


def test_prints_the_run_fingerprint_and_sees_one_changed_reward(tmp_path):
  same, changed = tmp_path / 'a.hdf5', tmp_path / 'b.hdf5'
  write_d4rl_file(same)
  write_d4rl_file(changed)
  with h5py.File(changed, 'r+') as f:
    f['rewards'][7] += 1.0
  result = _run([same, changed], tmp_path)
  assert result.returncode == 0, result.stderr[-2000:]
  lines = result.stdout.split('\n')
  expected = checkpoint.dataset_fingerprint(
      registry.load(registry.resolve(str(same), task='hopper')))
  assert lines[0] == f'{same} {expected}'
  assert lines[1].startswith(f'{changed} ') and expected not in lines[1]


def test_bad_file_is_one_error_line(tmp_path):
  bad = tmp_path / 'bad.hdf5'
  bad.write_bytes(b'not hdf5')
  result = _run([bad], tmp_path)
  assert result.returncode == 1
  assert 'bad.hdf5' in error_line(result, 'dataset_fingerprints.py')
