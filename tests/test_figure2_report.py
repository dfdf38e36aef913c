"""experiments/figure2_report.py: its statistics against NumPy on eval.csv
files written here, and its table/CSV/plot outputs."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, 'experiments'))

import figure2_report  # pylint: disable=g-import-not-at-top,wrong-import-position


def _write_eval_csv(run_dir, scores, steps, first_seed=0):
  os.makedirs(run_dir)
  with open(os.path.join(run_dir, 'eval.csv'), 'w', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=['step', 'seed', 'return_mean',
                                           'return_se', 'normalized_score',
                                           'episodes'])
    writer.writeheader()
    # Rows out of seed order, as nothing guarantees the order.
    for t, step in enumerate(steps):
      for seed in reversed(range(scores.shape[1])):
        writer.writerow(dict(step=step, seed=first_seed + seed,
                             return_mean=0.0,
                             return_se=0.0,
                             normalized_score=scores[t, seed], episodes=10))


def _report(runs, out):
  return subprocess.run(
      [sys.executable, os.path.join(REPO, 'experiments', 'figure2_report.py'),
       f'--runs={runs}', f'--out={out}'],
      capture_output=True, text=True, timeout=120, check=False)


def test_statistics_match_numpy(tmp_path):
  rng = np.random.default_rng(0)
  scores = rng.normal(50, 10, size=(7, 4))
  steps = np.arange(1, 8) * 10_000
  run_dir = tmp_path / 'umaze_exbc_m10'
  _write_eval_csv(str(run_dir), scores, steps)
  got_steps, got_scores = figure2_report.load_scores(str(run_dir))
  np.testing.assert_array_equal(got_steps, steps)
  np.testing.assert_allclose(got_scores, scores)
  summary = figure2_report.summarize(got_steps, got_scores)
  assert summary['seeds'] == 4 and summary['evaluations'] == 7
  assert summary['last_step'] == 70_000
  np.testing.assert_allclose(summary['final_mean'], scores[-1].mean())
  np.testing.assert_allclose(summary['final_std'], scores[-1].std(ddof=1))
  np.testing.assert_allclose(summary['training_mean'], scores.mean())
  np.testing.assert_allclose(summary['training_std'],
                             scores.std(axis=1, ddof=1).mean())
  np.testing.assert_allclose(summary['last5_mean'], scores[-5:].mean())
  # --up_to: a common step range for runs of different lengths.
  got_steps, got_scores = figure2_report.load_scores(str(run_dir), 45_000)
  np.testing.assert_array_equal(got_steps, steps[:4])
  np.testing.assert_allclose(got_scores, scores[:4])
  assert figure2_report.label('umaze_exbc_m10') == ('umaze', 'ExBC M=10')
  assert figure2_report.label('medium_imbc') == ('medium', 'ImBC')
  assert figure2_report.label('umaze_exbc_m1_printed') == (
      'umaze', 'ExBC M=1, printed eq. 15')
  assert figure2_report.label('medium_exbc_m1_lambda1') == (
      'medium', 'ExBC M=1, lambda=1')
  assert figure2_report.label('medium_imbc_lambda0.9') == (
      'medium', 'ImBC, lambda=0.9')
  assert figure2_report.label('medium_exbc_m10_dicealpha0.01') == (
      'medium', 'ExBC M=10, dice_alpha=0.01')
  assert figure2_report.label('medium_exbc_m1_lambda0_dicealpha0.01') == (
      'medium', 'ExBC M=1, lambda=0, dice_alpha=0.01')
  with pytest.raises(ValueError, match='cannot read the run name'):
    figure2_report.label('medium_exbc_m1_lambda')


def test_outputs(tmp_path):
  rng = np.random.default_rng(1)
  steps = np.arange(1, 4) * 10_000
  for name in ('umaze_exbc_m1', 'umaze_exbc_m10', 'medium_imbc'):
    _write_eval_csv(str(tmp_path / 'runs' / name),
                    rng.normal(50, 10, size=(3, 2)), steps)
  out = tmp_path / 'out' / 'fig2'
  proc = _report(tmp_path / 'runs', out)
  assert proc.returncode == 0, proc.stderr[-2000:]
  table = (tmp_path / 'out' / 'fig2.md').read_text().splitlines()
  assert len(table) == 2 + 3
  assert '| umaze | ExBC M=10 | 2 | 30,000 |' in '\n'.join(table)
  with open(tmp_path / 'out' / 'fig2.csv') as f:
    assert len(list(csv.DictReader(f))) == 3
  assert (tmp_path / 'out' / 'fig2.png').stat().st_size > 1000


def test_parts_of_a_run_merge_by_seed(tmp_path):
  """Seeds 0-2 and 3-4 trained as two programs are one 5-seed row; a part
  cut short limits the row to the steps both evaluated."""
  rng = np.random.default_rng(2)
  scores = rng.normal(50, 10, size=(4, 5))
  steps = np.arange(1, 5) * 10_000
  runs = tmp_path / 'runs'
  _write_eval_csv(str(runs / 'medium_exbc_m10_seeds3-4'), scores[:3, 3:],
                  steps[:3], first_seed=3)
  _write_eval_csv(str(runs / 'medium_exbc_m10_seeds0-2'), scores[:, :3],
                  steps)
  assert (figure2_report.run_name('medium_exbc_m10_seeds3-4')
          == 'medium_exbc_m10')
  got_steps, got, got_seeds = figure2_report.merge_parts(
      [str(runs / 'medium_exbc_m10_seeds3-4'),
       str(runs / 'medium_exbc_m10_seeds0-2')])
  np.testing.assert_array_equal(got_steps, steps[:3])
  np.testing.assert_allclose(got, scores[:3])
  np.testing.assert_array_equal(got_seeds, np.arange(5))
  out = tmp_path / 'out' / 'fig2'
  proc = _report(runs, out)
  assert proc.returncode == 0, proc.stderr[-2000:]
  table = (tmp_path / 'out' / 'fig2.md').read_text()
  assert '| medium | ExBC M=10 | 5 (in 2 programs) | 30,000 |' in table
  np.testing.assert_allclose(
      float(table.split('|')[-5].split('±')[0]), scores[2].mean(), atol=0.06)

  # A run of which only one part exists names its seeds; the episodes per
  # evaluation come from eval.csv.
  _write_eval_csv(str(runs / 'medium_imbc_seeds0-1'), scores[:, :2], steps)
  proc = _report(runs, out)
  assert proc.returncode == 0, proc.stderr[-2000:]
  table = (tmp_path / 'out' / 'fig2.md').read_text()
  assert '| medium | ImBC | 2 (seeds 0-1) | 40,000 | 10 |' in table
  assert figure2_report.seeds_text([3, 5], 1, split=True) == '2 (seeds 3,5)'
  assert figure2_report.seeds_text([0, 1, 2], 1, split=False) == '3'

  # Two parts holding the same seed are refused.
  _write_eval_csv(str(runs / 'medium_exbc_m10_seeds2-2'), scores[:, 2:3],
                  steps, first_seed=2)
  proc = _report(runs, out)
  assert proc.returncode != 0
  assert 'overlap in seeds' in proc.stderr


def test_eval_episodes_follow_up_to(tmp_path):
  run_dir = tmp_path / 'umaze_imbc'
  _write_eval_csv(str(run_dir), np.zeros((3, 1)), [10_000, 20_000, 30_000])
  path = run_dir / 'eval.csv'
  lines = path.read_text().splitlines()
  # The evaluation at 30k used 500 episodes instead of 10.
  lines[-1] = lines[-1].rsplit(',', 1)[0] + ',500'
  path.write_text('\n'.join(lines) + '\n')
  assert figure2_report.eval_episodes([str(run_dir)]) == [10, 500]
  assert figure2_report.eval_episodes([str(run_dir)], 20_000) == [10]
