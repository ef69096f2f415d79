"""Soak benchmark for `sgwam serve` (not a test): N requests from the published openpi-client.

Starts `sgwam serve` on the built-in tiny bundle (or --bundle) on a free loopback port, sends
--requests LIBERO-style observations (two 224x224 uint8 frames, a float64 state, a prompt)
through `WebsocketClientPolicy`, and reports round-trip p50/p99 and the server's resident memory
(VmRSS from /proc/<pid>/status) after request 10 and after the last one. RSS at the end more
than 5 % above RSS at request 10 is reported as growth (exit status 1).

    cargo build --release --bin sgwam
    python benches/serve_soak.py --backend wgpu      # interpreter: bash .ci/openpi_venv.sh
    python benches/serve_soak.py --backend cpu
"""

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--sgwam", default=os.path.join(here, "..", "target", "release", "sgwam"))
    ap.add_argument("--backend", default="wgpu", choices=["wgpu", "cpu", "auto"])
    ap.add_argument("--bundle", help="bundle directory (default: the built-in tiny bundle)")
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--image-size", default="224x224", help="the server's --image-size")
    ap.add_argument("--extra", default="", help="more `sgwam serve` flags, space-separated")
    args = ap.parse_args()
    if args.requests < 10:
        ap.error("--requests must be at least 10")

    cmd = [args.sgwam, "serve", "--backend", args.backend, "--port", "0", "--image-size", args.image_size]
    cmd += ["--bundle", args.bundle] if args.bundle else []
    cmd += args.extra.split()
    server = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        addr = None
        for line in server.stderr:
            sys.stderr.write(line)
            if "ready on ws://" in line:
                addr = line.split("ready on ws://")[1].split()[0]
                break
        if addr is None:
            raise SystemExit(f"sgwam serve exited ({server.wait()}) before it was ready")
        # Keep draining the server's log so it never blocks on a full pipe.
        threading.Thread(target=lambda: [sys.stderr.write(l) for l in server.stderr], daemon=True).start()
        host, port = addr.rsplit(":", 1)
        policy = websocket_client_policy.WebsocketClientPolicy(host, int(port))
        meta = policy.get_server_metadata()
        h, a, s = meta["action_horizon"], meta["action_dim"], meta["state_dim"]

        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(8)]
        lat_ms, timing, rss = [], [], {}
        state = rng.normal(size=s)
        for i in range(1, args.requests + 1):
            obs = {
                "observation/image": frames[i % 8],
                "observation/wrist_image": frames[(i + 3) % 8],
                "observation/state": state,
                "prompt": "put the black bowl on the plate",
            }
            t = time.perf_counter()
            out = policy.infer(obs)
            lat_ms.append((time.perf_counter() - t) * 1e3)
            timing.append(out["server_timing"])
            act = out["actions"]
            assert act.shape == (h, a) and np.isfinite(act).all(), (act.shape, i)
            # Follow the actions like a robot would, within the joints' range: an unbounded
            # random walk leaves the bundle's statistics after a few hundred requests, and the
            # server rightly refuses such a state.
            state = np.clip(state + 0.01 * np.resize(act[0].astype(np.float64), s), -3.0, 3.0)
            if i in (10, args.requests) or i % 100 == 0:
                rss[i] = rss_kib(server.pid)
        lat = np.array(lat_ms)
        r10, rn = rss[10], rss[args.requests]
        growth = (rn - r10) / r10 * 100
        result = {
            "backend": meta["backend"],
            "image_size": meta["image_size"],
            "requests": args.requests,
            "p50_ms": round(float(np.percentile(lat, 50)), 2),
            "p99_ms": round(float(np.percentile(lat, 99)), 2),
            "server_p50_ms": {k: round(float(np.median([t[k] for t in timing if k in t])), 2) for k in timing[-1]},
            "rss_at_10_mib": round(r10 / 1024, 1),
            f"rss_at_{args.requests}_mib": round(rn / 1024, 1),
            "rss_growth_pct": round(growth, 2),
            "rss_every_100_mib": {k: round(v / 1024, 1) for k, v in sorted(rss.items())},
        }
        print(json.dumps(result))
        return 0 if growth <= 5.0 else 1
    finally:
        server.terminate()
        server.wait(timeout=60)


if __name__ == "__main__":
    sys.exit(main())
