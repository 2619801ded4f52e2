#!/usr/bin/env python3
"""Builds the workspace's test binaries and runs them three at a time, longest first.

`cargo test` runs its test binaries one after another, and most of rhpipe's end-to-end
binaries keep only ~1.5 of the machine's 2 cores busy (process start-up, files, a browser
waiting for frames, the kill test's sleeps): running several at once fills the gaps. Two at
once still left 12% of the 2 cores idle; three took the warm suite from 4 min 7 s to
3 min 53 s here. Each binary runs as `cargo test`
would run it (its package's folder as the working directory, CARGO_MANIFEST_DIR set), with
the arguments given to this script (libtest's: a name filter, `--nocapture`, ...). A binary's
output is printed when it ends (in full when it fails); every binary runs even after a
failure, and the exit status says whether all passed.

Durations of the last run are kept in target/test-durations.json to start the longest first
(a fresh clone starts from scripts/test-durations.json, a run's file committed).
RHPIPE_TEST_JOBS sets how many run at once (default 3).
"""

import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DURATIONS = ROOT / "target" / "test-durations.json"
COMMITTED_DURATIONS = ROOT / "scripts" / "test-durations.json"


def test_binaries():
    """(name, executable, package folder) of every test target, as cargo built them."""
    build = subprocess.run(
        ["cargo", "test", "--locked", "--workspace", "--no-run", "--message-format=json-render-diagnostics"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        check=True,
        text=True,
    )
    binaries = []
    for line in build.stdout.splitlines():
        message = json.loads(line) if line.startswith("{") else {}
        if message.get("reason") == "compiler-artifact" and message.get("executable") and message["profile"]["test"]:
            package = Path(message["manifest_path"]).parent
            kind = "unittests" if message["target"]["kind"] != ["test"] else "tests"
            name = f"{package.relative_to(ROOT) if package != ROOT else '.'}: {kind} {message['target']['name']}"
            binaries.append((name, message["executable"], package))
    return binaries


def main():
    args = sys.argv[1:]
    jobs = int(os.environ.get("RHPIPE_TEST_JOBS", "3"))
    binaries = test_binaries()
    previous = {}
    for path in (DURATIONS, COMMITTED_DURATIONS):
        try:
            previous = json.loads(path.read_text())
            break
        except (OSError, ValueError):
            continue
    binaries.sort(key=lambda b: -previous.get(b[0], 0.0))
    durations, failed, lock = {}, [], threading.Lock()

    def run(binary):
        name, executable, package = binary
        started = time.monotonic()
        env = dict(os.environ, CARGO_MANIFEST_DIR=str(package))
        done = subprocess.run([executable, *args], cwd=package, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, errors="replace")
        seconds = time.monotonic() - started
        summary = [l for l in done.stdout.splitlines() if l.startswith("test result:")]
        with lock:
            durations[name] = seconds
            status = "ok" if done.returncode == 0 else f"FAILED (exit {done.returncode})"
            print(f"{seconds:7.1f} s  {name}  {status}  {summary[-1] if summary else ''}", flush=True)
            if done.returncode != 0:
                failed.append(name)
                print(done.stdout, flush=True)

    started = time.monotonic()
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        list(pool.map(run, binaries))
    DURATIONS.write_text(json.dumps(durations, indent=1, sort_keys=True) + "\n")
    print(f"{len(binaries)} test binaries in {time.monotonic() - started:.1f} s, {jobs} at a time", flush=True)
    if failed:
        print("failed:\n  " + "\n  ".join(failed), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
