#!/usr/bin/env python3
"""Scale-out benchmark: the same evaluation (MNIST test, all 10,000 maps, 10 robots,
T = 12, seed 0, mnist-star4, with the centralized CNN's row as the API adds it) run

  * in one process (`mapswarm eval`) on 1 core and on 2 cores,
  * sharded through a throw-away PostgreSQL (Debian's server, initdb in a temp folder) by an
    API node that runs nothing (`serve --workers 0`) and 1 or 2 `mapswarm worker --threads 1`
    pinned one core each (taskset),

each `--runs` times (default 3). It checks that every sharded report's rows equal the
in-process ones, and reports wall times (POST to done, as a client sees it), the scaling
efficiency t(1 worker) / (2 · t(2 workers)) and the queue's overhead per shard
(t(1 worker) − t(in-process, 1 core)) / shards.

  scripts/bench-scale-out.py target/release/mapswarm --out docs/reports/bench-scale-out.json
"""

import argparse
import glob
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def as_user(cmd):
    return (["runuser", "-u", "postgres", "--"] + cmd) if os.geteuid() == 0 else cmd


class Postgres:
    def __init__(self):
        bins = sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(p.split("/")[-2]))
        if not bins:
            raise SystemExit("PostgreSQL's server is not installed: apt-get install postgresql")
        self.bin = bins[-1]
        self.dir = tempfile.mkdtemp(prefix="mapswarm-pg-bench")
        os.chmod(self.dir, 0o777)
        self.data = os.path.join(self.dir, "cluster")
        subprocess.run(as_user([f"{self.bin}/initdb", "-D", self.data, "-U", "mapswarm", "--auth=trust", "--no-sync"]),
                       check=True, stdout=subprocess.DEVNULL, cwd=self.dir)
        self.port = free_port()
        self.proc = subprocess.Popen(as_user([f"{self.bin}/postgres", "-D", self.data, "-p", str(self.port),
                                              "-c", "listen_addresses=127.0.0.1",
                                              "-c", f"unix_socket_directories={self.data}"]),
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=self.dir)
        for _ in range(300):
            if subprocess.run(["pg_isready", "-h", "127.0.0.1", "-p", str(self.port)], stdout=subprocess.DEVNULL).returncode == 0:
                return
            time.sleep(0.1)
        raise SystemExit("PostgreSQL did not start")

    def database(self, name):
        subprocess.run(["psql", "-h", "127.0.0.1", "-p", str(self.port), "-U", "mapswarm", "-d", "postgres",
                        "-qc", f"CREATE DATABASE {name}"], check=True)
        return f"postgres://mapswarm@127.0.0.1:{self.port}/{name}"

    def stop(self):
        subprocess.run(as_user([f"{self.bin}/pg_ctl", "stop", "-m", "fast", "-D", self.data]),
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=self.dir)
        self.proc.kill()
        shutil.rmtree(self.dir, ignore_errors=True)


def env():
    return dict(os.environ, MAPSWARM_ASSETS=os.path.join(ROOT, "assets"), RUST_LOG="warn")


def in_process(bin, cores, maps):
    out = tempfile.mktemp(suffix=".json")
    cmd = ["taskset", "-c", cores, bin, "eval", "--model", os.path.join(ROOT, "assets/models/mnist-star4"), "--robots", "10", "--horizon", "12",
           "--seeds", "1", "--samples", str(maps), "--central", os.path.join(ROOT, "assets/models/mnist-central"),
           "--out", out]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    with open(out) as f:
        report = json.load(f)
    return wall, report


def http(method, url, body=None):
    req = urllib.request.Request(url, method=method, data=None if body is None else json.dumps(body).encode(),
                                 headers={"content-type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.load(r)


def sharded(bin, pg, name, workers, maps, shard_maps):
    url = pg.database(name)
    data = tempfile.mkdtemp(prefix="mapswarm-bench-api")
    port = free_port()
    procs = [subprocess.Popen([bin, "serve", "--bind", f"127.0.0.1:{port}", "--data", data, "--database", url,
                               "--workers", "0", "--no-rerun-live", "--shard-maps", str(shard_maps)],
                              env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            http("GET", f"{base}/api/health")
            break
        except Exception:
            time.sleep(0.1)
    for k in range(workers):
        scratch = tempfile.mkdtemp(prefix="mapswarm-bench-worker")
        procs.append(subprocess.Popen(["taskset", "-c", str(k), bin, "worker", "--database", url, "--threads", "1",
                                       "--data", scratch, "--shard-maps", str(shard_maps)],
                                      env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    time.sleep(1.0)  # the workers are up and polling before the clock starts
    body = {"model": "mnist-star4", "experiment": "accuracy", "robots": [10], "horizon": 12, "seeds": [0],
            "samples": maps}
    start = time.perf_counter()
    job = http("POST", f"{base}/api/evaluations", body)
    while True:
        view = http("GET", f"{base}{job['url']}")
        if view["status"] not in ("queued", "running"):
            break
        time.sleep(0.02)
    wall = time.perf_counter() - start
    for p in procs:
        p.terminate()
    for p in procs:
        p.wait()
    shutil.rmtree(data, ignore_errors=True)
    if view["status"] != "done":
        raise SystemExit(f"evaluation ended {view['status']}: {view.get('error')}")
    return wall, view["report"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bin")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--maps", type=int, default=10000)
    ap.add_argument("--shard-maps", type=int, default=1000)
    ap.add_argument("--out")
    a = ap.parse_args()
    pg = Postgres()
    runs = []
    try:
        for r in range(a.runs):
            one_core, ref = in_process(a.bin, "0", a.maps)
            two_cores, _ = in_process(a.bin, "0,1", a.maps)
            w1, rep1 = sharded(a.bin, pg, f"bench{r}a", 1, a.maps, a.shard_maps)
            w2, rep2 = sharded(a.bin, pg, f"bench{r}b", 2, a.maps, a.shard_maps)
            for rep in (rep1, rep2):
                if rep["rows"] != ref["rows"] or rep["centralized"] != ref["centralized"]:
                    raise SystemExit("a sharded report differs from the in-process one")
            run = {"in_process_1_core_s": one_core, "in_process_2_cores_s": two_cores,
                   "workers_1_s": w1, "workers_2_s": w2}
            print(json.dumps({k: round(v, 2) for k, v in run.items()}), flush=True)
            runs.append(run)
    finally:
        pg.stop()
    # One team row × one seed, and the central CNN's row: each in ceil(maps / shard_maps).
    shards = 2 * -(-a.maps // a.shard_maps)
    med = lambda key: sorted(r[key] for r in runs)[len(runs) // 2]
    summary = {
        "setting": {"model": "mnist-star4", "maps": a.maps, "robots": 10, "horizon": 12, "seeds": [0],
                    "shard_maps": a.shard_maps, "shards": shards, "cores": os.cpu_count()},
        "runs": runs,
        "median": {k: med(k) for k in runs[0]},
        "accuracy": ref["rows"][0]["accuracy"],
        "central_accuracy": ref["centralized"]["accuracy"],
    }
    m = summary["median"]
    summary["speedup_2_workers"] = m["workers_1_s"] / m["workers_2_s"]
    summary["scaling_efficiency"] = m["workers_1_s"] / (2 * m["workers_2_s"])
    summary["queue_overhead_per_shard_s"] = (m["workers_1_s"] - m["in_process_1_core_s"]) / shards
    print(json.dumps(summary, indent=2))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(summary, f, indent=2)


if __name__ == "__main__":
    main()
