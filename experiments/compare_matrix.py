r"""One table of methods x datasets from compare.py reports.

compare.py writes one report per invocation, and a table that grows over
many device sessions has one result folder (and report) per dataset. This
joins their CSVs into one matrix: a row per method, a column per dataset.

  python experiments/compare_matrix.py \
      --reports=experiments/results/compare/gpu_hopper_random/hopper_random.csv,...\
      --out=experiments/results/compare/table

OUT.md has three tables: the final score (mean ± std across seeds, the best
mean of each column in bold, the behaviour policy's score below), the mean
over training, and updates/s per seed with the card (and the program size
where a row ran in parts, since a smaller program runs each seed faster). A
pair that no report holds reads "not run". The budget must be one budget: a
line under the tables names every row whose seeds or steps differ from the
most common ones, and every dataset whose rows trained on different data
(the CSV's dataset_fingerprint). OUT.csv is the long form, one line per pair
present. Both files are written whole or not at all.
"""

from __future__ import annotations

import collections
import csv
import os
import sys

from absl import app
from absl import flags

_REPORTS = flags.DEFINE_list('reports', None, 'compare.py CSV reports.')
_METHODS = flags.DEFINE_list(
    'methods', ['imbc', 'exbc', 'edac', 'sac_n', 'cql', 'iql', 'td3_bc'],
    'Row order; methods of the reports not named here follow, in the order '
    'the reports give them.')
_OUT = flags.DEFINE_string('out', None, 'Output prefix (.md, .csv).')

# What a row needs from compare.py's CSV.
REQUIRED_COLUMNS = ('method', 'dataset', 'seeds', 'steps', 'score',
                    'final_mean', 'final_std', 'training_mean',
                    'behaviour_score', 'updates_per_second_per_seed',
                    'device', 'dataset_fingerprint')
NOT_RUN = 'not run'


class MatrixError(Exception):
  """A report that cannot be joined; the message names it and the fix."""


def read_reports(paths: list[str]) -> tuple[list[dict], list[str]]:
  """The rows of every report, and the datasets in the order first seen."""
  rows, datasets, seen = [], [], {}
  for path in paths:
    if not os.path.isfile(path):
      raise MatrixError(f'no report at {path}: give the .csv that '
                        'compare.py --out=PREFIX wrote as PREFIX.csv')
    with open(path, newline='') as f:
      reader = csv.DictReader(f)
      missing = [c for c in REQUIRED_COLUMNS
                 if c not in (reader.fieldnames or [])]
      if missing:
        raise MatrixError(f'{path} is not a compare.py report (no column '
                          f'{", ".join(missing)}); make it again with '
                          'compare.py --report_only')
      for line, row in enumerate(reader, start=2):
        key = (row['method'], row['dataset'])
        if key in seen:
          raise MatrixError(f'{key[0]} on {key[1]} is in both {seen[key]} '
                            f'and {path}:{line}; give each pair one report')
        seen[key] = f'{path}:{line}'
        try:
          for column in ('final_mean', 'final_std', 'training_mean',
                         'updates_per_second_per_seed'):
            row[column] = float(row[column])
          row['behaviour_score'] = (float(row['behaviour_score'])
                                    if row['behaviour_score'] else None)
          row['seeds'], row['steps'] = int(row['seeds']), int(row['steps'])
          # Reports from before compare.py ran rows in parts have no column.
          row['programs'] = int(row.get('programs') or 1)
          # A report from before this column split evenly (compare.py's
          # --parts: consecutive sizes differing by <= 1).
          n, p = row['seeds'], row['programs']
          row['program_seeds'] = row.get('program_seeds') or '+'.join(
              str((k + 1) * n // p - k * n // p) for k in range(p))
        except ValueError as e:
          raise MatrixError(f'{path}:{line}: {e}; make the report again '
                            'with compare.py --report_only') from None
        if row['dataset'] not in datasets:
          datasets.append(row['dataset'])
        rows.append(row)
  return rows, datasets


def card(device: str) -> str:
  """'NVIDIA H100 80GB HBM3' -> 'H100': the column stays narrow."""
  for word in device.split():
    if word[:1] in 'ABHLV' and word[1:].isdigit():
      return word
  return device


def rate_cell(row: dict) -> str:
  """Updates/s per seed and the card; a row run in parts says how many
  seeds each program held, because per-seed rates grow as programs shrink."""
  where = card(row['device'])
  sizes = row['program_seeds'].split('+')
  if len(sizes) > 1:
    # One size for an even split ("5-seed programs"), else each ("2+8-seed").
    where += f", {sizes[0] if len(set(sizes)) == 1 else '+'.join(sizes)}"
    where += '-seed programs'
  return f"{row['updates_per_second_per_seed']:,.0f} ({where})"


def budget_notes(rows: list[dict]) -> list[str]:
  """Lines naming the rows off the common budget and mixed-data datasets."""
  notes = []
  counts = collections.Counter((r['seeds'], r['steps']) for r in rows)
  common = counts.most_common(1)[0][0] if counts else None
  for r in rows:
    if (r['seeds'], r['steps']) != common:
      notes.append(f"!! {r['method']} on {r['dataset']}: {r['seeds']} seeds "
                   f"x {r['steps']:,} steps, not the table's {common[0]} x "
                   f'{common[1]:,}')
  by_dataset = collections.defaultdict(set)
  for r in rows:
    by_dataset[r['dataset']].add(r['dataset_fingerprint'])
  for dataset, prints in by_dataset.items():
    if len(prints) > 1:
      notes.append(f'!! {dataset}: the rows did not all train on the same '
                   'data (see its compare.py report)')
  return notes


def matrix_markdown(rows: list[dict], datasets: list[str],
                    methods: list[str]) -> str:
  cells = {(r['method'], r['dataset']): r for r in rows}
  head = '| method | ' + ' | '.join(datasets) + ' |'
  rule = '|---|' + '---|' * len(datasets)

  def table(title, cell):
    lines = [title, '', head, rule]
    for method in methods:
      lines.append(f'| {method} | ' + ' | '.join(
          cell(cells[method, d]) if (method, d) in cells else NOT_RUN
          for d in datasets) + ' |')
    return lines

  best = {}
  for d in datasets:
    present = [r for r in rows if r['dataset'] == d]
    best[d] = max(r['final_mean'] for r in present)

  def final(r):
    text = f"{r['final_mean']:.1f} ± {r['final_std']:.1f}"
    if r['score'] != 'normalised':
      text += ' (return)'
    return f'**{text}**' if r['final_mean'] == best[r['dataset']] else text

  counts = collections.Counter((r['seeds'], r['steps']) for r in rows)
  seeds, steps = counts.most_common(1)[0][0]
  lines = table(f'Final score, mean ± std across {seeds} seeds, after '
                f'{steps:,} steps (normalised unless marked):', final)
  behaviour = []
  for d in datasets:
    scores = {r['behaviour_score'] for r in rows if r['dataset'] == d}
    scores.discard(None)
    behaviour.append(f'{scores.pop():.1f}' if len(scores) == 1 else '—')
  lines.append('| *behaviour policy* | ' + ' | '.join(behaviour) + ' |')
  lines += [''] + table(
      'Mean over training (the evaluations every row of the dataset has):',
      lambda r: f"{r['training_mean']:.1f}")
  lines += [''] + table('Updates/s per seed (card):', rate_cell)
  notes = budget_notes(rows)
  if notes:
    lines += [''] + notes
  return '\n'.join(lines) + '\n'


def write_whole(path: str, text: str) -> None:
  """Writes text to path through a temporary file, so that a reader never
  sees half a table."""
  tmp = path + '.tmp'
  with open(tmp, 'w', newline='') as f:
    f.write(text)
  os.replace(tmp, path)


def long_csv(rows: list[dict]) -> str:
  columns = ['method', 'dataset', 'seeds', 'programs', 'program_seeds',
             'steps', 'score', 'final_mean', 'final_std', 'training_mean',
             'behaviour_score', 'updates_per_second_per_seed', 'device',
             'dataset_fingerprint']
  lines = [','.join(columns)]
  for r in rows:
    lines.append(','.join('' if r[c] is None else str(r[c]) for c in columns))
  return '\n'.join(lines) + '\n'


def main(argv):
  if len(argv) > 1:
    sys.exit(f'compare_matrix.py: error: unexpected arguments: '
             f'{" ".join(argv[1:])}')
  try:
    rows, datasets = read_reports(_REPORTS.value)
  except MatrixError as e:
    sys.exit(f'compare_matrix.py: error: {e}')
  if not rows:
    sys.exit('compare_matrix.py: error: the reports hold no rows; run '
             'compare.py until a pair has finished')
  methods = list(_METHODS.value)
  for r in rows:
    if r['method'] not in methods:
      methods.append(r['method'])
  text = matrix_markdown(rows, datasets, methods)
  out_dir = os.path.dirname(os.path.abspath(_OUT.value))
  if not os.path.isdir(out_dir):
    sys.exit(f'compare_matrix.py: error: no directory {out_dir} for --out; '
             'make it first')
  write_whole(_OUT.value + '.csv', long_csv(rows))
  write_whole(_OUT.value + '.md', text)
  print(text, end='')


if __name__ == '__main__':
  flags.mark_flags_as_required(['reports', 'out'])
  app.run(main)
