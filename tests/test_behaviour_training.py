"""experiments/train_behaviour_policies.py across calls (--progress_dir): the
continued plan keeps the checkpoint spacing, another run's progress is
refused, and (slow) a run paused twice finishes with every checkpoint."""

import json
import os
import subprocess
import sys

from absl import app
import pytest

from cli_helpers import subprocess_env

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, 'experiments'))

import train_behaviour_policies as tbp  # pylint: disable=g-import-not-at-top,wrong-import-position


@pytest.mark.parametrize('task', ['hopper', 'halfcheetah'])
def test_continued_plan_keeps_the_checkpoint_spacing(task):
  hp = tbp.resolve_hparams(task, 'ppo', None, None, [])
  total = hp['num_evals'] - 1
  planned = tbp.planned_env_steps('ppo', hp)
  per_checkpoint = planned // total
  assert per_checkpoint * total == planned
  for done in range(1, total):
    segment = tbp.continuation_hparams('ppo', hp, done)
    assert segment['num_evals'] == total - done + 1
    assert (tbp.planned_env_steps('ppo', segment)
            == (total - done) * per_checkpoint)
    # Everything but the plan's length stays as in the table.
    assert {k: v for k, v in segment.items()
            if k not in ('num_timesteps', 'num_evals')} == {
                k: v for k, v in hp.items()
                if k not in ('num_timesteps', 'num_evals')}
  with pytest.raises(ValueError, match='nothing to continue'):
    tbp.continuation_hparams('ppo', hp, total)


def test_progress_of_another_run_is_refused(tmp_path):
  identity = dict(task='hopper', trainer='ppo', seed=0,
                  hyper_parameters=dict(num_evals=5, learning_rate=1e-3))
  progress = tbp.Progress(str(tmp_path), identity)
  assert progress.checkpoints() == [] and progress.brax_params() is None
  save_dir = progress.start_segment(seed=0, device='cpu')
  assert save_dir == str(tmp_path / 'brax_segment_0')
  state = json.loads((tmp_path / tbp.PROGRESS_FILE).read_text())
  assert state['segments'][0]['start_env_steps'] == 0
  # The same run reads it back; another seed or other settings do not.
  assert tbp.Progress(str(tmp_path), identity).state['segments']
  with pytest.raises(app.UsageError, match='holds another run .seed'):
    tbp.Progress(str(tmp_path), dict(identity, seed=1))
  with pytest.raises(app.UsageError, match='hyper_parameters differs'):
    tbp.Progress(str(tmp_path), dict(
        identity, hyper_parameters=dict(num_evals=5, learning_rate=3e-4)))


SMOKE = ('num_envs=8,batch_size=8,num_minibatches=2,unroll_length=10,'
         'num_updates_per_batch=1,num_eval_envs=4,num_resets_per_eval=0')


@pytest.mark.slow
def test_a_paused_run_continues_to_every_checkpoint(tmp_path):
  """A 1 s limit pauses after 2 checkpoints (the fewest it stops at), the
  second call adds the third and last, then the run is finalised."""
  args = [sys.executable,
          os.path.join(REPO, 'experiments', 'train_behaviour_policies.py'),
          '--task=hopper', '--num_timesteps=2400', '--num_evals=4',
          '--eval_episodes=8', f'--out_dir={tmp_path / "out"}',
          f'--progress_dir={tmp_path / "progress"}',
          '--train_time_limit_s=1', f'--hparams={SMOKE}']
  env = dict(subprocess_env(), PYTHONPATH=REPO)
  first = subprocess.run(args, env=env, capture_output=True, text=True,
                         timeout=900, check=False)
  assert first.returncode == 3, first.stderr[-3000:]
  assert 'paused with 2 of 3 checkpoints' in first.stdout
  state = json.loads(
      (tmp_path / 'progress' / 'hopper' / tbp.PROGRESS_FILE).read_text())
  assert [c['env_steps'] for c in state['checkpoints']] == [800, 1600]
  assert not (tmp_path / 'out' / 'hopper' / 'expert.npz').exists()

  second = subprocess.run(args, env=env, capture_output=True, text=True,
                          timeout=900, check=False)
  assert second.returncode == 0, second.stderr[-3000:]
  assert 'continuing after checkpoint 1 (1,600 env steps)' in second.stdout
  from imexbc_jax.data import behaviour  # pylint: disable=g-import-not-at-top
  expert = behaviour.load_policy(tmp_path / 'out' / 'hopper' / 'expert.npz')
  meta = expert.metadata
  assert meta['final_training_env_steps'] == 2400
  assert meta['training_stopped_at_time_limit'] is False
  assert [(s['start_env_steps'], s['end_env_steps'], s['seed'])
          for s in meta['training_segments']] == [(0, 1600, 0),
                                                  (1600, 2400, 1)]
  # The progress folder is consumed by the finished run.
  assert not (tmp_path / 'progress' / 'hopper').exists()
