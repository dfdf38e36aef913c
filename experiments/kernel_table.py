"""Per-kernel GPU time from a jax.profiler trace (the trace.json.gz it writes).

  python experiments/kernel_table.py TRACE_DIR [--top=25]

Sums device-side event durations by kernel name and prints the top entries
with their share of the total kernel time, so a profile can be read without
TensorBoard. Where the directory also holds ``hlo.txt`` (the compiled
module's text, as profile_update.py writes it), each kernel is shown with
the HLO instruction that launched it, shapes included.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import sys


def kernel_times(trace_dir: str):
  path = glob.glob(f'{trace_dir}/**/*.trace.json.gz', recursive=True)[0]
  with gzip.open(path) as f:
    trace = json.load(f)
  # Device streams are the processes whose name mentions the GPU.
  device_pids = {e['pid'] for e in trace['traceEvents']
                 if e.get('ph') == 'M' and e.get('name') == 'process_name'
                 and '/device:GPU' in str(e.get('args', {}).get('name', ''))}
  totals = collections.Counter()
  counts = collections.Counter()
  for e in trace['traceEvents']:
    if e.get('ph') == 'X' and e.get('pid') in device_pids:
      totals[e['name']] += e.get('dur', 0)
      counts[e['name']] += 1
  return totals, counts


def hlo_lines(trace_dir: str) -> dict:
  """Instruction name -> its HLO line, from hlo.txt under trace_dir."""
  paths = glob.glob(f'{trace_dir}/**/hlo.txt', recursive=True)
  if not paths:
    return {}
  lines = {}
  pattern = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = (.*)$')
  with open(paths[0]) as f:
    for line in f:
      match = pattern.match(line)
      if match:
        # Trace kernel names use '_' where HLO names use '.'.
        lines.setdefault(match.group(1).replace('.', '_'), match.group(2))
  return lines


def main(argv):
  top = 25
  for arg in argv[2:]:
    if arg.startswith('--top='):
      top = int(arg.split('=', 1)[1])
  totals, counts = kernel_times(argv[1])
  hlo = hlo_lines(argv[1])
  total = sum(totals.values()) or 1
  print(f'{len(totals)} distinct kernels, {sum(counts.values())} launches, '
        f'{total / 1e3:.1f} ms of kernel time')
  for name, us in totals.most_common(top):
    print(f'{100 * us / total:5.1f}%  {us / 1e3:8.2f} ms  x{counts[name]:<6d} '
          f'{name[:110]}')
    if name in hlo:
      print(f'{"":30s}{hlo[name][:150]}')


if __name__ == '__main__':
  main(sys.argv)
