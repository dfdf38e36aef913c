"""Prints each dataset's fingerprint: the sha256 that a training run records
as ``identity.dataset_fingerprint`` in its config.json (over the loaded
arrays, not the file, whose attrs name the machine's package versions).

Two machines that print the same line made the same data, so a run on one
trained on exactly what the other would make:

  python experiments/dataset_fingerprints.py \
      --datasets=hopper-medium-mjx-v0,halfcheetah-medium-mjx-v0

Generated names are made in $IMEXBC_DATA if missing, with C MuJoCo (as
imexbc-train's default --data_backend does).
"""

import sys

from absl import app
from absl import flags

_DATASETS = flags.DEFINE_list('datasets', None, 'Dataset names or paths.',
                              required=True)
_ENV = flags.DEFINE_string('env', None, 'The env of files that do not record '
                           'theirs, as imexbc-train --env.')


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {" ".join(argv[1:])}')
  # pylint: disable=g-import-not-at-top
  from imexbc_jax import checkpoint
  from imexbc_jax.data import registry
  from imexbc_jax.data.d4rl import DatasetError
  for name in _DATASETS.value:
    try:
      info = registry.resolve(name, task=_ENV.value, backend='mujoco')
      dataset = registry.load(info)
    except DatasetError as e:
      sys.exit(f'dataset_fingerprints.py: error: {e}')
    print(f'{name} {checkpoint.dataset_fingerprint(dataset)}', flush=True)


if __name__ == '__main__':
  app.run(main)
