"""The Parquet and DuckDB side of `cargo bench --bench duckdb`.

    python3 benches/duckdb_helper.py convert DIR
        DIR/steps.arrow and DIR/places.arrow (Arrow IPC files the bench wrote) into
        DIR/steps.parquet and DIR/places.parquet (zstd, pyarrow's defaults otherwise).

    python3 benches/duckdb_helper.py sizes DIR
        one JSON line: the compressed bytes of each column of each Parquet file, and the
        file's bytes.

    python3 benches/duckdb_helper.py serve DIR
        answers queries over those Parquet files with DuckDB: each stdin line is a JSON
        {"sql": ...}; each answer one JSON line {"ms": ..., "rows": [...]}, the time of
        `execute` + `fetchall` alone.
"""

import json
import os
import sys
import time


def convert(d):
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = {}
    for table in ("steps", "places"):
        src, dst = os.path.join(d, table + ".arrow"), os.path.join(d, table + ".parquet")
        with pa.memory_map(src) as f:
            reader = pa.ipc.open_file(f)
            writer = None
            for i in range(reader.num_record_batches):
                batch = reader.get_batch(i)
                if writer is None:
                    writer = pq.ParquetWriter(dst + ".tmp", batch.schema, compression="zstd")
                writer.write_batch(batch)
            writer.close()
        os.replace(dst + ".tmp", dst)


def sizes(d):
    import pyarrow.parquet as pq

    out = {}
    for table in ("steps", "places"):
        dst = os.path.join(d, table + ".parquet")
        meta = pq.ParquetFile(dst).metadata
        columns = {}
        for g in range(meta.num_row_groups):
            rg = meta.row_group(g)
            for c in range(rg.num_columns):
                col = rg.column(c)
                columns[col.path_in_schema] = columns.get(col.path_in_schema, 0) + col.total_compressed_size
        out[table] = {"bytes": os.path.getsize(dst), "rows": meta.num_rows, "columns": columns}
    print(json.dumps(out), flush=True)


def serve(d):
    import duckdb

    con = duckdb.connect()
    for table in ("steps", "places"):
        path = os.path.join(d, table + ".parquet").replace("'", "''")
        con.execute(f"CREATE VIEW {table} AS SELECT * FROM read_parquet('{path}')")
    threads = con.execute("SELECT current_setting('threads')").fetchone()[0]
    print(json.dumps({"ready": True, "duckdb": duckdb.__version__, "threads": threads}), flush=True)
    for line in sys.stdin:
        sql = json.loads(line)["sql"]
        t = time.perf_counter()
        rows = con.execute(sql).fetchall()
        ms = (time.perf_counter() - t) * 1e3
        print(json.dumps({"ms": ms, "rows": rows}), flush=True)


if __name__ == "__main__":
    commands = {"convert": convert, "sizes": sizes, "serve": serve}
    if len(sys.argv) != 3 or sys.argv[1] not in commands:
        sys.exit(__doc__)
    try:
        import duckdb  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as e:
        sys.exit(f"{e}: run scripts/install-deps.sh (duckdb and pyarrow, pinned there)")
    commands[sys.argv[1]](sys.argv[2])
