#!/usr/bin/env python3
"""Build an sdvsearch index on a Ray cluster: one `index build --shard I/N` task per shard,
retried when it fails or its worker dies, then one `index publish` of every split.

    scripts/ray_index.py --logs /data/logs --index /data/index --work /data/splits \
        --shards 16 [--address HOST:PORT] [--bin sdvsearch] [-- EXTRA BUILD ARGS]

Each shard builds into WORK/shard-I-of-N, an index directory of its own on a filesystem
every worker and the driver see (NFS, a mounted bucket). A shard build is incremental and
commits every few logs, so a retried task goes on from the last commit of the killed one
and ends with the same split; re-running the whole job re-tags only new and changed logs.
Nothing is published until every shard has its split manifest, and the publish replaces
the index's splits in one atomic step: a search sees the old index or the new one.

Prints one JSON object per line: a line per shard as it lands, then a summary (wall time,
each shard's build time, retries, the time to reach the cluster and to publish).
"""

import argparse
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

SPLIT_MANIFEST = "sdvsearch-split.json"


def die_with_parent():
    """Makes the child die with the Ray worker (Linux prctl PR_SET_PDEATHSIG), so a killed
    worker never leaves a build running beside its retry."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def build_shard(index, count, logs, work, binary, extra, jobs):
    """One shard: `sdvsearch index build --shard index/count` into WORK/shard-index-of-count."""
    out = Path(work) / f"shard-{index:05}-of-{count:05}"
    # Each attempt leaves a line, so that retries can be counted afterwards.
    with open(Path(work) / f"shard-{index:05}-of-{count:05}.attempts", "a") as f:
        f.write(f"{os.getpid()} {time.time():.3f}\n")
    cmd = [binary, "index", "build", "--shard", f"{index}/{count}", "--index", str(out),
           "--jobs", str(jobs), "--logs", *logs, *extra]
    started = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=die_with_parent)
    seconds = time.monotonic() - started
    finished = (out / SPLIT_MANIFEST).is_file()
    # Exit 2 with a split manifest: the shard is indexed, some logs could not be (they are
    # reported, not retried: a bad log stays bad).
    if proc.returncode == 0 or (proc.returncode == 2 and finished):
        failed = [l for l in proc.stderr.splitlines() if l.startswith("skipped:")]
        return {"shard": f"{index}/{count}", "dir": str(out), "seconds": round(seconds, 3),
                "report": proc.stdout.strip().splitlines()[-1:], "failed": failed}
    tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
    raise RuntimeError(f"shard {index}/{count}: `{' '.join(cmd)}` exited with {proc.returncode}: {tail}")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", nargs="+", required=True, help="log directories or files")
    p.add_argument("--index", required=True, help="the index to publish into")
    p.add_argument("--work", required=True, help="where the shards build their splits (shared)")
    p.add_argument("--shards", type=int, required=True, help="number of shards")
    p.add_argument("--address", default=None, help="the Ray cluster (default: start a local one)")
    p.add_argument("--bin", default=shutil.which("sdvsearch") or "sdvsearch", help="the sdvsearch binary")
    p.add_argument("--retries", type=int, default=3, help="retries of a failed or killed shard")
    p.add_argument("--cpus-per-task", type=int, default=1, help="CPUs a shard takes (its --jobs)")
    p.add_argument("--concurrency", type=int, default=0,
                   help="at most this many shards at a time (default: as many as the cluster runs)")
    p.add_argument("extra", nargs=argparse.REMAINDER, help="after --: more `index build` arguments")
    a = p.parse_args()
    extra = a.extra[1:] if a.extra[:1] == ["--"] else a.extra
    if not 1 <= a.shards <= 65536:
        sys.exit(f"error: --shards must be 1 to 65536, not {a.shards}")
    binary = os.path.abspath(a.bin) if os.path.exists(a.bin) else a.bin
    if shutil.which(binary) is None:
        sys.exit(f"error: {a.bin}: no sdvsearch binary there (pass --bin)")
    logs = [os.path.abspath(l) for l in a.logs]
    for l in logs:
        if not os.path.exists(l):
            sys.exit(f"error: {l}: no such log file or directory")
    work = os.path.abspath(a.work)
    os.makedirs(work, exist_ok=True)
    for stale in Path(work).glob("*.attempts"):  # attempts are counted per run
        stale.unlink()
    # Ray's notice about accelerator variables is not ours to act on.
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    try:
        import ray
    except ImportError:
        sys.exit("error: the `ray` Python package is missing: run scripts/install-deps.sh")

    started = time.monotonic()
    ray.init(address=a.address, include_dashboard=False, logging_level="warning",
             log_to_driver=False)
    init_s = time.monotonic() - started
    task = ray.remote(num_cpus=a.cpus_per_task, max_retries=a.retries, retry_exceptions=True)(build_shard)
    submitted = {}
    pending = []
    queue = list(range(a.shards))

    def submit():
        while queue and (a.concurrency <= 0 or len(pending) < a.concurrency):
            ref = task.remote(queue.pop(0), a.shards, logs, work, binary, extra, a.cpus_per_task)
            submitted[ref] = time.monotonic()
            pending.append(ref)

    submit()
    landed, errors = [], []
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        submit()
        ref = done[0]
        try:
            r = ray.get(ref)
        except Exception as e:  # the task's error after its retries, or a lost worker
            errors.append(str(e).strip().splitlines()[-1])
            continue
        r["latency"] = round(time.monotonic() - submitted[ref], 3)
        stem = Path(r["dir"]).name
        attempts = Path(work) / f"{stem}.attempts"
        r["attempts"] = len(attempts.read_text().splitlines()) if attempts.is_file() else 1
        landed.append(r)
        print(json.dumps(r), flush=True)
    if errors:
        for e in errors:
            print(f"error: {e}", file=sys.stderr)
        sys.exit(f"error: {len(errors)} of {a.shards} shards failed after {a.retries} retries; nothing published")
    landed.sort(key=lambda r: r["dir"])
    publish_started = time.monotonic()
    pub = subprocess.run([binary, "index", "publish", "--index", a.index, *[r["dir"] for r in landed]],
                         capture_output=True, text=True)
    if pub.returncode != 0:
        sys.exit(f"error: publish failed: {pub.stderr.strip()}")
    wall = time.monotonic() - started
    summary = {
        "published": pub.stdout.strip(),
        "shards": a.shards,
        "wall_s": round(wall, 3),
        "build_s": [r["seconds"] for r in landed],
        "retried": sum(r["attempts"] - 1 for r in landed),
        "failed_logs": sum(len(r["failed"]) for r in landed),
        "ray_init_s": round(init_s, 3),
        "publish_s": round(time.monotonic() - publish_started, 3),
    }
    print(json.dumps(summary), flush=True)
    ray.shutdown()


if __name__ == "__main__":
    main()
