r"""How closely two training runs agree: their ``log.csv`` files, step by step.

    .venv/bin/python benchmarks/compare_logs.py RUN_A RUN_B

Prints the number of steps in each, how many rows are bit-identical, and the largest
relative difference of every logged loss term (the time column left out).
"""

from __future__ import annotations

import argparse
import csv

from bandprec.training.rundir import RunDir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_a")
    parser.add_argument("run_b")
    args = parser.parse_args()
    a, b = (list(csv.DictReader(RunDir(r).log.read_text().splitlines())) for r in (args.run_a, args.run_b))
    keys = [k for k in a[0] if k in b[0] and k != "time" and not k.startswith(("w_", "x_"))]
    rows = list(zip(a, b))
    same = sum(all(ra[k] == rb[k] for k in keys) for ra, rb in rows)
    print(f"{args.run_a}: {len(a)} steps, {args.run_b}: {len(b)} steps; {same} of {len(rows)} common rows bit-identical")
    print("| logged value | largest relative difference |\n|---|---|")
    for k in keys:
        worst = max(abs(float(ra[k]) - float(rb[k])) / max(abs(float(rb[k])), 1e-300) for ra, rb in rows)
        print(f"| {k} | {worst:.2g} |")


if __name__ == "__main__":
    main()
