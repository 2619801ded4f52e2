#!/usr/bin/env python3
"""Mean ± sd over seeds of a sweep's variants (the paper's Table 2 with replicates).

`rhpipe run -m ... sweep=manifests/ablation.yaml train.seed=1,2,3 report.out=OUT` writes
each (variant, seed) report under OUT/variants/<variant>_train.seed=<seed>/; this script
groups those folders by variant and writes OUT/ablation_seeds.{md,csv}: per variant and
column the mean over its seeds and the sample standard deviation (ddof 1), from the
reports' table1.csv (PSNR ... IoU) and ground_truth.csv (GT error overall, eye, mouth).
Every variant must have the same seeds; a column empty in any seed stays empty.

    python3 scripts/ablation_seeds.py OUT
"""

import csv
import re
import statistics
import sys
from pathlib import Path

SEED = re.compile(r"^(?P<variant>.*?)_?train\.seed=(?P<seed>\d+)$")
# (file, column in it, column in the output, decimals)
COLUMNS = [
    ("ground_truth.csv", "Overall ↓", "GT error ↓", 5),
    ("ground_truth.csv", "Eye ↓", "eye ↓", 5),
    ("ground_truth.csv", "Mouth ↓", "mouth ↓", 5),
    ("table1.csv", "PSNR ↑", "PSNR ↑", 2),
    ("table1.csv", "SSIM ↑", "SSIM ↑", 4),
    ("table1.csv", "LPIPS ↓", "LPIPS ↓", 4),
    ("table1.csv", "CD ↓", "CD ↓", 5),
    ("table1.csv", "D-Err. ↓", "D-Err. ↓", 5),
    ("table1.csv", "N-Cons. ↑", "N-Cons. ↑", 4),
    ("table1.csv", "Sil. IoU ↑", "IoU ↑", 4),
]


def read_method_row(path: Path, method: str) -> dict:
    with path.open(newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r["Method"] == method]
    if len(rows) != 1:
        sys.exit(f"{path}: expected one `{method}` row, found {len(rows)}")
    return rows[0]


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    out = Path(sys.argv[1])
    groups: dict[str, dict[int, Path]] = {}
    for folder in sorted((out / "variants").iterdir()):
        match = SEED.match(folder.name)
        if not match:
            sys.exit(f"{folder}: not a `<variant>_train.seed=<seed>` folder (sweep with train.seed=1,2,3)")
        groups.setdefault(match["variant"] or "base", {})[int(match["seed"])] = folder
    # The sweep's own order (its ablation.csv lists the variants as it ran them).
    ran = out / "ablation.csv"
    if ran.is_file():
        with ran.open(newline="", encoding="utf-8") as f:
            labels = [r["Variant"].replace(" ", "_").replace("/", "_") for r in csv.DictReader(f)]
        order = {}
        for label in labels:
            match = SEED.match(label)
            order.setdefault((match["variant"] if match else label) or "base", len(order))
        groups = dict(sorted(groups.items(), key=lambda g: order.get(g[0], len(order))))
    seeds = {tuple(sorted(s)) for s in groups.values()}
    if len(seeds) != 1:
        sys.exit(f"the variants do not share their seeds: {sorted(seeds)}")
    header = ["variant", "seeds"] + [c[2] for c in COLUMNS]
    table = []
    for variant, by_seed in groups.items():
        row = [variant, ",".join(str(s) for s in sorted(by_seed))]
        for file, column, _, decimals in COLUMNS:
            values = []
            for folder in by_seed.values():
                text = read_method_row(folder / file, "reghead").get(column, "")
                values.append(float(text) if text.strip() else None)
            if None in values:
                row.append("")
                continue
            mean, sd = statistics.fmean(values), statistics.stdev(values)
            row.append(f"{mean:.{decimals}f} ± {sd:.{decimals}f}")
        table.append(row)
    with (out / "ablation_seeds.csv").open("w", newline="", encoding="utf-8") as f:
        csv.writer(f).writerows([header] + table)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell or "—" for cell in row) + " |" for row in table]
    (out / "ablation_seeds.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
