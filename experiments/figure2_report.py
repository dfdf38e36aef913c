"""Figure-2 report: normalised-score curves of several multi-seed runs.

Reads the ``eval.csv`` of each run directory given (as written by
``imexbc-train``; directories named MAZE_ALGO[_mM], as gpu_figure2.sh makes
them), and writes a markdown table, a CSV and one plot per maze:

  python experiments/figure2_report.py --runs=/tmp/figure2 --out=experiments/results/figure2

A run trained in parts (``--first_seed``; directories MAZE_ALGO[_mM]_seedsA-B,
as gpu_figure2.sh names them) is merged by seed into one row, over the steps
that every part evaluated.

Columns: the seeds (with their indices where only some parts of a split run
exist), the episodes per seed in each evaluation, the final score (mean and
standard deviation across seeds), the
mean over all evaluations of the across-seed mean and of the across-seed
standard deviation (Figure 2's variance comparison), and the mean of the last
five evaluations.
"""

from __future__ import annotations

import csv
import glob
import os
import re

from absl import app
from absl import flags
import numpy as np

_RUNS = flags.DEFINE_string('runs', None, 'Directory holding run directories.')
_OUT = flags.DEFINE_string('out', None, 'Output prefix (.md, .csv, .png).')
_UP_TO = flags.DEFINE_integer(
    'up_to', None, 'Use only evaluations at steps <= this, so that runs of '
    'different lengths (an unfinished one) compare over the same steps.')


def load_scores(run_dir: str, up_to: int | None = None):
  """eval.csv -> (steps (T,), normalised scores (T, S)), steps <= up_to."""
  steps, _, scores = load_seed_scores(run_dir, up_to)
  return steps, scores


def load_seed_scores(run_dir: str, up_to: int | None = None):
  """eval.csv -> (steps (T,), seed indices (S,), scores (T, S))."""
  by_step: dict[int, dict[int, float]] = {}
  with open(os.path.join(run_dir, 'eval.csv')) as f:
    for row in csv.DictReader(f):
      if up_to is not None and int(row['step']) > up_to:
        continue
      if row['normalized_score'] in ('', 'None'):
        raise ValueError(f'{run_dir}: no normalised score (unknown R_max)')
      by_step.setdefault(int(row['step']), {})[int(row['seed'])] = float(
          row['normalized_score'])
  steps = np.array(sorted(by_step))
  seeds = sorted(by_step[steps[0]])
  scores = np.array([[by_step[s][i] for i in seeds] for s in steps])
  return steps, np.array(seeds), scores


_PART = re.compile(r'_seeds\d+-\d+$')
# gpu_figure2.sh's FIGURE2_TAG for a --lambda_ or --dice_alpha variant, e.g.
# 'lambda1' or 'dicealpha0.01'.
_LAMBDA_TAG = re.compile(r'lambda\d+(\.\d+)?')
_DICE_ALPHA_TAG = re.compile(r'dicealpha\d+(\.\d+)?')


def run_name(directory_name: str) -> str:
  """'medium_exbc_m10_seeds0-4' -> 'medium_exbc_m10' (the run it is part of)."""
  return _PART.sub('', directory_name)


def eval_episodes(run_dirs, up_to: int | None = None) -> list[int]:
  """The distinct episode counts per seed per evaluation in the runs' eval.csv
  at steps <= up_to (the medium runs use 500, the umaze runs 1000)."""
  counts = set()
  for run_dir in run_dirs:
    with open(os.path.join(run_dir, 'eval.csv')) as f:
      counts.update(int(row['episodes']) for row in csv.DictReader(f)
                    if up_to is None or int(row['step']) <= up_to)
  return sorted(counts)


def seeds_text(seed_ids, parts: int, split: bool) -> str:
  """'5', '10 (in 2 programs)', or '5 (seeds 0-4)' for a run of which only
  some parts exist (split: its directories name their seeds)."""
  seed_ids = sorted(int(i) for i in seed_ids)
  text = str(len(seed_ids))
  if parts > 1:
    return text + f' (in {parts} programs)'
  if split or seed_ids != list(range(len(seed_ids))):
    contiguous = seed_ids == list(range(seed_ids[0], seed_ids[-1] + 1))
    listed = (f'{seed_ids[0]}-{seed_ids[-1]}' if contiguous
              else ','.join(map(str, seed_ids)))
    return text + f' (seeds {listed})'
  return text


def merge_parts(run_dirs, up_to: int | None = None):
  """The parts of one run -> (steps, scores (T, S), seed indices (S,)) over
  the steps every part evaluated, seeds in index order. Overlapping seeds are
  an error."""
  loaded = [load_seed_scores(d, up_to) for d in run_dirs]
  common = sorted(set.intersection(*(set(s.tolist()) for s, _, _ in loaded)))
  if not common:
    raise ValueError(f'{", ".join(run_dirs)}: the parts share no evaluation '
                     f'step')
  seeds = np.concatenate([ids for _, ids, _ in loaded])
  if len(set(seeds.tolist())) != len(seeds):
    raise ValueError(f'{", ".join(run_dirs)}: the parts overlap in seeds '
                     f'{sorted(seeds.tolist())}')
  columns = np.concatenate(
      [scores[np.isin(steps, common)] for steps, _, scores in loaded], axis=1)
  order = np.argsort(seeds)
  return np.array(common), columns[:, order], seeds[order]


def summarize(steps, scores) -> dict:
  std = scores.std(axis=1, ddof=1) if scores.shape[1] > 1 else np.zeros(
      len(steps))
  return dict(seeds=scores.shape[1], evaluations=len(steps),
              last_step=int(steps[-1]),
              final_mean=float(scores[-1].mean()), final_std=float(std[-1]),
              training_mean=float(scores.mean()),
              training_std=float(std.mean()),
              last5_mean=float(scores[-5:].mean()))


def label(name: str) -> tuple[str, str]:
  """'umaze_exbc_m10' -> ('umaze', 'ExBC M=10'); a trailing '_printed' marks
  a run with the value loss of eq. 15 as printed (--value_loss_form=printed,
  which every ExBC run before that flag used): 'ExBC M=10, printed eq. 15';
  '_lambda1' marks a run with --lambda_=1: 'ExBC M=1, lambda=1', and
  '_dicealpha0.01' one with --dice_alpha=0.01; tags may follow one another
  ('_lambda0_dicealpha0.01': 'lambda=0, dice_alpha=0.01')."""
  parts = name.split('_')
  maze, algo = parts[0], parts[1]
  text = {'exbc': 'ExBC', 'imbc': 'ImBC'}.get(algo, algo)
  rest = parts[2:]
  if rest and rest[0].startswith('m') and rest[0][1:].isdigit():
    text += f' M={rest.pop(0)[1:]}'
  for tag in rest:
    if tag == 'printed':
      text += ', printed eq. 15'
    elif _LAMBDA_TAG.fullmatch(tag):
      text += f', lambda={tag[len("lambda"):]}'
    elif _DICE_ALPHA_TAG.fullmatch(tag):
      text += f', dice_alpha={tag[len("dicealpha"):]}'
    else:
      raise ValueError(f'{name}: cannot read the run name (MAZE_ALGO[_mM]'
                       f'[_printed][_lambdaX][_dicealphaX][_seedsA-B])')
  return maze, text


def main(argv):
  del argv
  runs = sorted(d for d in glob.glob(os.path.join(_RUNS.value, '*'))
                if os.path.exists(os.path.join(d, 'eval.csv')))
  if not runs:
    raise app.UsageError(f'no run directories with eval.csv in {_RUNS.value}')
  groups: dict[str, list[str]] = {}
  for run_dir in runs:
    groups.setdefault(run_name(os.path.basename(run_dir)), []).append(run_dir)
  rows, curves = [], {}
  def order(name):  # M in numeric order (1, 10, 20), not as text
    return [(0, int(t[1:]), '') if t[:1] == 'm' and t[1:].isdigit()
            else (1, 0, t) for t in name.split('_')]
  for name, run_dirs in sorted(groups.items(), key=lambda kv: order(kv[0])):
    try:
      maze, method = label(name)
      steps, scores, seed_ids = merge_parts(run_dirs, _UP_TO.value)
    except ValueError as e:
      raise app.UsageError(str(e)) from None
    split = any(_PART.search(os.path.basename(d)) for d in run_dirs)
    rows.append(dict(maze=maze, method=method, run=name, parts=len(run_dirs),
                     seeds_text=seeds_text(seed_ids, len(run_dirs), split),
                     episodes='/'.join(map(str, eval_episodes(run_dirs, _UP_TO.value))),
                     **summarize(steps, scores)))
    curves.setdefault(maze, []).append((method, steps, scores))

  os.makedirs(os.path.dirname(os.path.abspath(_OUT.value)), exist_ok=True)
  with open(_OUT.value + '.csv', 'w', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
  lines = ['| maze | method | seeds | steps | episodes per eval | '
           'final (mean ± std) | mean over training | '
           'across-seed std over training | last 5 evals |',
           '|' + ' --- |' * 9]
  for r in rows:
    lines.append(
        f"| {r['maze']} | {r['method']} | {r['seeds_text']}"
        f" | {r['last_step']:,} | {r['episodes']} |"
        f" {r['final_mean']:.1f} ± {r['final_std']:.1f} |"
        f" {r['training_mean']:.1f} | {r['training_std']:.1f} |"
        f" {r['last5_mean']:.1f} |")
  table = '\n'.join(lines)
  with open(_OUT.value + '.md', 'w') as f:
    f.write(table + '\n')
  print(table)

  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  fig, axes = plt.subplots(1, len(curves), figsize=(6 * len(curves), 4),
                           squeeze=False)
  for ax, (maze, entries) in zip(axes[0], sorted(curves.items())):
    for method, steps, scores in entries:
      centre = scores.mean(axis=1)
      # The table's std (ddof=1), so the band matches its numbers.
      spread = (scores.std(axis=1, ddof=1) if scores.shape[1] > 1
                else np.zeros(len(steps)))
      ax.plot(steps, centre, label=f'{method} ({scores.shape[1]} seeds)')
      ax.fill_between(steps, centre - spread, centre + spread, alpha=0.2)
    ax.set_title(f'maze2d-{maze}-mjx-v1 (±1 std across seeds)')
    ax.set_xlabel('gradient steps')
    ax.set_ylabel('normalised score')
    ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(_OUT.value + '.png', dpi=100)


if __name__ == '__main__':
  flags.mark_flags_as_required(['runs', 'out'])
  app.run(main)
