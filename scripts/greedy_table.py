"""Markdown table of greedy returns per scenario and algorithm, with the hover / nearest baselines.

    python scripts/greedy_table.py OUT

Reads the `pfdrl evaluate --json` files that scripts/greedy_eval.sh writes: `base_<scenario>_<policy>.json`
for the baselines and `<study>_<scenario>_<label>_s<seed>.json` for trained runs. Each run's
greedy return is the mean over its 16 evaluation episodes and UAVs; the table gives the mean over
runs with a 95% percentile-bootstrap CI (pfdrl_cli.analysis.metrics.summarize).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from pfdrl_cli.analysis import metrics as mt


def main(folder: Path) -> None:
    runs: dict[tuple[str, str], list[dict]] = defaultdict(list)
    base: dict[tuple[str, str], dict] = {}
    for p in sorted(folder.glob("*.json")):
        d = json.loads(p.read_text())
        if p.name.startswith("base_"):
            _, sc, policy = p.stem.split("_")
            base[(sc, policy)] = d
        else:
            _, sc, label, _seed = p.stem.split("_")
            runs[(sc, label)].append(d)
    print("| scenario | policy | runs | greedy return [95% CI] | vs hover | vs nearest | objective 6a (Mbit/s) "
          "| flight + compute energy / UAV (J) |")
    print("| --- | --- | ---: | --- | ---: | ---: | ---: | ---: |")
    for sc in sorted({k[0] for k in runs}):
        hover, nearest = base[(sc, "hover")], base[(sc, "nearest")]
        for policy, d in (("hover", hover), ("nearest", nearest)):
            print(f"| {sc} | `{policy}` (baseline) | - | {d['mean_return']:.2f} | | | {d['avg_rate_bps'] / 1e6:.3f} "
                  f"| {np.mean(d['per_uav_energy_j']):.0f} |")
        for (s, label), ds in sorted(runs.items()):
            if s != sc:
                continue
            st = mt.summarize(np.array([d["mean_return"] for d in ds]))
            rate = np.mean([d["avg_rate_bps"] for d in ds]) / 1e6
            energy = np.mean([np.mean(d["per_uav_energy_j"]) for d in ds])
            print(f"| {sc} | {label} | {st['n']} | {st['mean']:.2f} [{st['ci_low']:.2f}, {st['ci_high']:.2f}] | "
                  f"{st['mean'] - hover['mean_return']:+.2f} | {st['mean'] - nearest['mean_return']:+.2f} | "
                  f"{rate:.3f} | {energy:.0f} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
