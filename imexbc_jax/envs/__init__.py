"""Locomotion and Maze2D envs, batched evaluation and normalized scores.

Importing this package imports no simulator: ``make_env`` (and
``tasks.make_env``, which also builds Maze2D) does, on first use. The MJX
Maze2D module itself is ``imexbc_jax.envs.maze2d``.
"""

from imexbc_jax.envs.evaluate import EvalResult
from imexbc_jax.envs.evaluate import make_evaluator
from imexbc_jax.envs.evaluate import make_random_evaluator
from imexbc_jax.envs.evaluate import make_sampling_evaluator
from imexbc_jax.envs.evaluate import summarize
from imexbc_jax.envs.locomotion import EPISODE_LENGTH
from imexbc_jax.envs.locomotion import LOCOMOTION_TASKS
from imexbc_jax.envs.locomotion import make_env
from imexbc_jax.envs.scores import normalized_score
from imexbc_jax.envs.scores import reference_returns
from imexbc_jax.envs import tasks

__all__ = (
    'EPISODE_LENGTH',
    'EvalResult',
    'LOCOMOTION_TASKS',
    'make_env',
    'make_evaluator',
    'make_random_evaluator',
    'make_sampling_evaluator',
    'normalized_score',
    'reference_returns',
    'summarize',
    'tasks',
)
