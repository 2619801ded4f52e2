"""Opens rhpipe's Parquet outputs with pyarrow, polars and duckdb, unchanged, and checks
they agree with each other. Usage: check_outputs.py KEY_DIR EXPECTED_ROWS

Prints one line per reader; exits non-zero on any disagreement.
"""
import glob
import os
import sys

import duckdb
import polars as pl
import pyarrow.dataset as ds
import pyarrow.parquet as pq

key_dir, expected_rows = sys.argv[1], int(sys.argv[2])
parts = sorted(glob.glob(os.path.join(key_dir, "part-*.parquet")))
assert parts, f"no parts in {key_dir}"

arrow_table = ds.dataset(parts, format="parquet").to_table()
for part in parts:
    pq.ParquetFile(part).metadata  # footer readable
polars_frame = pl.read_parquet(os.path.join(key_dir, "part-*.parquet"))
duck_rows = duckdb.sql(f"select count(*) from read_parquet('{key_dir}/part-*.parquet')").fetchall()[0][0]
duck_identities = duckdb.sql(f"select count(distinct identity) from read_parquet('{key_dir}/part-*.parquet')").fetchall()[0][0]
rejections = pq.read_table(sorted(glob.glob(os.path.join(key_dir, "rejections", "part-*.parquet"))))

print(f"pyarrow rows={arrow_table.num_rows} columns={arrow_table.column_names}")
print(f"polars rows={polars_frame.height} dtypes={[str(d) for d in polars_frame.dtypes]}")
print(f"duckdb rows={duck_rows} identities={duck_identities}")
print(f"rejections columns={rejections.column_names}")
assert arrow_table.num_rows == polars_frame.height == duck_rows == expected_rows
sorted_arrow = arrow_table.sort_by([("identity", "ascending"), ("expression", "ascending")]).to_pylist()
sorted_polars = polars_frame.sort(["identity", "expression"]).to_dicts()
assert sorted_arrow == sorted_polars, "pyarrow and polars disagree"
assert rejections.column_names == ["identity", "expression", "scope", "stage", "code", "message", "source"]
print("ok")
