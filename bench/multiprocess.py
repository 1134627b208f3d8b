"""One frame over 2 processes (jax.distributed, 1 host device each) vs 1 process.

    python bench/multiprocess.py [--width 1024 --height 1024 --scene marbles --runs 3]

Starts the processes itself on 127.0.0.1 and prints, per mode, the median ms of a warm
frame for 1 process with 1 device, 1 process with 2 devices and 2 processes with 1 device
each (all images compared bit for bit with the first).
"""

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time


def worker(a):
    import numpy as np

    import jaxcgt
    if a.nproc > 1:
        jaxcgt.distributed.initialize(f"127.0.0.1:{a.port}", a.nproc, a.rank, local_devices=1)
    else:
        jaxcgt.configure_host_devices()          # $JAXCGT_HOST_DEVICES devices
    import jax
    anim = jaxcgt.builtin_animation(a.scene)
    out = {}
    for mode in ("raycast", "full"):
        r = jaxcgt.AnimationRenderer(anim, a.width, a.height, mode=mode,
                                     devices=None if a.nproc > 1 else a.devices)
        img, _ = r.render(0.0)
        laps = []
        for _ in range(a.runs):
            t0 = time.perf_counter()
            img, _ = r.render(0.0)
            jax.block_until_ready(img)
            laps.append(time.perf_counter() - t0)
        out[mode] = 1e3 * statistics.median(laps)
        if a.rank == 0:
            np.save(f"{a.prefix}-{mode}.npy", np.asarray(img))
    if a.rank == 0:
        print(json.dumps(out))
    if a.nproc > 1:
        jaxcgt.distributed.shutdown()


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scene", default="marbles")
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=1024)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--json")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    for k in ("nproc", "rank", "port", "devices"):
        p.add_argument(f"--{k}", type=int, default=1 if k != "rank" else 0)
    p.add_argument("--prefix", default="/tmp/jaxcgt-mp")
    a = p.parse_args()
    if a.worker:
        return worker(a)
    import numpy as np
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    base = [sys.executable, __file__, "--worker", "--scene", a.scene, "--width", str(a.width),
            "--height", str(a.height), "--runs", str(a.runs)]
    rows = {}
    for label, nproc, dev in (("1 process, 1 device", 1, 1), ("1 process, 2 devices", 1, 2),
                              ("2 processes, 1 device each", 2, 1)):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        prefix = f"{a.prefix}-{nproc}-{dev}"
        e = dict(env, JAXCGT_HOST_DEVICES=str(dev))
        procs = [subprocess.Popen(base + ["--nproc", str(nproc), "--rank", str(k), "--port",
                                          str(port), "--devices", str(dev), "--prefix", prefix],
                                  env=e, stdout=subprocess.PIPE, text=True)
                 for k in range(nproc)]
        outs = [q.communicate()[0] for q in procs]
        rows[label] = json.loads(outs[0].strip().splitlines()[-1])
        rows[label]["identical"] = all(
            np.array_equal(np.load(f"{prefix}-{m}.npy"), np.load(f"{a.prefix}-1-1-{m}.npy"))
            for m in ("raycast", "full"))
    print(f"{a.scene} {a.width}x{a.height}, median of {a.runs} warm frames, ms\n")
    print("| configuration | raycast | full | identical to 1 device |\n|---|---|---|---|")
    for label, r in rows.items():
        print(f"| {label} | {r['raycast']:.0f} | {r['full']:.0f} | "
              f"{'yes' if r['identical'] else 'NO'} |")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
