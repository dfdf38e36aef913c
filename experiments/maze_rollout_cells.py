"""Where does a trained maze policy take the ball? One episode per reset cell.

Rolls out seed SEED of a run's latest checkpoint (``policy.numpy_policy``) in
C MuJoCo from the centre of every cell a reset can pick, and prints the
return, the cell the ball ends in and its final speed:

  python experiments/maze_rollout_cells.py --workdir=runs/exbc --maze=medium

Used for the "Why medium fails" notes in BUILD_NOTES.md.
"""

import json
import os
import sys

from absl import app
from absl import flags
import mujoco
import numpy as np

from imexbc_jax import policy
from imexbc_jax.envs import maze2d

_WORKDIR = flags.DEFINE_string('workdir', None, 'Run directory.', required=True)
_MAZE = flags.DEFINE_enum('maze', 'umaze', list(maze2d.LAYOUTS), 'Layout.')
_SEED = flags.DEFINE_integer('seed', 0, 'Seed index of the run.')
_REWARD = flags.DEFINE_enum('reward_type', 'sparse', list(maze2d.REWARD_TYPES),
                            'Reward summed into the return.')


def main(argv):
  del argv
  maze = _MAZE.value
  marker = os.path.join(_WORKDIR.value, 'config.json')
  if not os.path.exists(marker):
    sys.exit(f'maze_rollout_cells.py: error: {_WORKDIR.value} holds no run '
             f'(no config.json); pass the --workdir of an imexbc-train run')
  try:
    with open(marker) as f:
      task = json.load(f).get('task')
    if task not in (f'maze2d-{maze}', f'maze2d-{maze}-dense'):
      raise policy.RunError(f'{_WORKDIR.value} was trained for {task}, not '
                            f'maze2d-{maze}; pass the --maze it was trained on')
    act = policy.numpy_policy(_WORKDIR.value, seed=_SEED.value)
  except (OSError, ValueError) as e:  # RunError is a ValueError.
    sys.exit(f'maze_rollout_cells.py: error: {e}')
  model = maze2d.mj_model(maze)
  goal = maze2d.cell_to_xy(maze2d.goal_cell(maze))
  returns = []
  for cell in maze2d.reset_cells(maze):
    data = mujoco.MjData(model)
    data.qpos[:] = maze2d.cell_to_xy(cell)
    mujoco.mj_forward(model, data)
    ret = 0.0
    for _ in range(maze2d.EPISODE_LENGTHS[maze]):
      obs = np.concatenate([data.qpos, data.qvel]).astype(np.float32)[None]
      maze2d.mujoco_step(model, data, act(obs)[0])
      ret += float(maze2d.reward(data.qpos, goal, _REWARD.value))
    end = tuple(int(c) for c in maze2d.xy_to_cell(data.qpos))
    returns.append(ret)
    print(f'start {tuple(int(c) for c in cell)}: return {ret:6.1f}, ends in '
          f'{end} at speed {np.linalg.norm(data.qvel):.2f}')
  print(f'mean return {np.mean(returns):.1f} over {len(returns)} starts')


if __name__ == '__main__':
  app.run(main)
