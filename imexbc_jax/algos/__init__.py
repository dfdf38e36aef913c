"""Registry of offline-RL algorithms: each module has default_config() and
make(config, obs_dim, act_dim) -> Algorithm; a module that takes settings
from the data (TD3+BC's observation statistics) also has
config_for_dataset(config, dataset) -> config, called through
``config_for_dataset`` below before make.

The paper's methods are imbc and exbc; the baselines (sac_n, edac, cql, iql,
td3_bc) share their networks, data, training loop, evaluation, checkpoints
and CLI.
"""

from __future__ import annotations

import types
from typing import Any

from imexbc_jax.types import Dataset

from imexbc_jax.algos import cql
from imexbc_jax.algos import edac
from imexbc_jax.algos import exbc
from imexbc_jax.algos import imbc
from imexbc_jax.algos import iql
from imexbc_jax.algos import sac_n
from imexbc_jax.algos import td3_bc

_REGISTRY = {m.NAME: m for m in (cql, edac, exbc, imbc, iql, sac_n, td3_bc)}
ALGORITHMS = tuple(sorted(_REGISTRY))


def get(name: str) -> types.ModuleType:
  """Returns the algorithm module registered as ``name``."""
  if name not in _REGISTRY:
    raise ValueError(f'unknown algorithm {name!r}: choose one of '
                     f'{", ".join(ALGORITHMS)}')
  return _REGISTRY[name]


def config_for_dataset(module: types.ModuleType, config: Any,
                       dataset: Dataset) -> Any:
  """The config to ``make`` ``module`` with for training on ``dataset``:
  ``config`` plus what the algorithm measures on the data (on the host, once),
  or ``config`` itself for an algorithm that measures nothing."""
  measure = getattr(module, 'config_for_dataset', None)
  return config if measure is None else measure(config, dataset)


__all__ = ['ALGORITHMS', 'config_for_dataset', 'cql', 'edac', 'exbc', 'get',
           'imbc', 'iql', 'sac_n', 'td3_bc']
