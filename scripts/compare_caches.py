"""Compares the newest output of every stage in two rhpipe caches: Parquet tables column by
column (all but measured seconds) and the report's files line by line (all but the Time
column). Exit status 1 when anything else differs. Used to prove that a refactor leaves
outputs unchanged:

    .venv/bin/python scripts/compare_caches.py CACHE_BEFORE CACHE_AFTER
"""
import glob
import os
import re
import sys

import pyarrow as pa
import pyarrow.parquet as pq


def newest(cache, stage_dir):
    key = open(os.path.join(cache, stage_dir, "LATEST")).read().strip()
    files = sorted(glob.glob(os.path.join(cache, stage_dir, key, "part-*.parquet")))
    table = pa.concat_tables([pq.read_table(f) for f in files])
    return key, table.select([n for n in table.column_names if "seconds" not in n])


def without_times(text):
    # The report's Time column: "12.34 s" cells, the only measured numbers in its files.
    return re.sub(r"\d+\.\d+ s\b", "<time>", text)


def report_files(table):
    data = table.to_pydict()
    return dict(zip(data["path"], data["bytes"]))


def main(a, b):
    differ = False
    for stage_dir in sorted(os.path.basename(d) for d in glob.glob(os.path.join(a, "*-v*")) if os.path.isdir(d)):
        try:
            (key_a, table_a), (key_b, table_b) = newest(a, stage_dir), newest(b, stage_dir)
        except (FileNotFoundError, ValueError) as e:
            print(f"{stage_dir:14} not in both caches ({e})")
            differ = True
            continue
        if stage_dir.startswith("report-"):
            files_a, files_b = report_files(table_a), report_files(table_b)
            changed = [p for p in sorted(set(files_a) | set(files_b)) if p not in files_a or p not in files_b or (
                files_a[p] != files_b[p] and (not p.endswith((".md", ".csv", ".tex", ".html")) or without_times(files_a[p].decode()) != without_times(files_b[p].decode())))]
            print(f"{stage_dir:14} {len(files_a)} files {'identical but for measured times' if not changed else 'DIFFERENT: ' + ', '.join(changed)}")
            differ |= bool(changed)
            continue
        same = table_a.equals(table_b)
        print(f"{stage_dir:14} {table_a.num_rows:6} rows {'identical' if same else 'DIFFERENT'} (keys {'same' if key_a == key_b else 'differ'})")
        if not same and table_a.schema == table_b.schema and table_a.num_rows == table_b.num_rows:
            print("               columns:", ", ".join(n for n in table_a.column_names if not table_a[n].equals(table_b[n])))
        differ |= not same
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
