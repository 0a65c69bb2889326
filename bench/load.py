"""Load test of the service on loopback, and its overhead over `Predictor.predict`.

    python bench/load.py --clients 8 --duration 20                 # starts `unitt serve` itself
    python bench/load.py --url http://127.0.0.1:7860 --clients 4   # an already running server

Part 1: N concurrent clients POST the same pair to /disparity for a bounded time; prints
p50/p95/p99 latency, throughput, the status counts, and whether every answer was a 200 or
a 503 with Retry-After (the only answers allowed under load).
Part 2 (only when this script started the server, so it knows the model and settings): the
end-to-end time of one /disparity call (client side: upload, decode, inference, encoding,
JSON) against `Predictor.predict` alone on the same pair in this process, median of
--repeats, one at a time; target: overhead under 15%.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PAIR = (REPO / "static/examples/pair1_left.png", REPO / "static/examples/pair1_right.png")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(args: argparse.Namespace, port: int) -> subprocess.Popen:
    env = {
        **os.environ,
        "UNITT_DEVICE": args.device,
        "UNITT_PRECISION": "fp32",
        "UNITT_LOG_LEVEL": "warning",
        "UNITT_UI": "false",
        "UNITT_QUEUE_SIZE": str(args.queue_size),
        "UNITT_INFERENCE_THREADS": "1",
        "UNITT_JOBS_DIR": str(Path(args.workdir) / "jobs"),
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    }
    if args.tile_size:
        env["UNITT_TILE_SIZE"] = json.dumps(args.tile_size)
    cmd = [sys.executable, "-m", "model.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    if args.checkpoint:
        cmd += ["--checkpoint", args.checkpoint]
    return subprocess.Popen(cmd, cwd=REPO, env=env)


def wait_ready(base: str, proc: subprocess.Popen | None, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise SystemExit(f"the server exited with {proc.returncode}")
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"{base} was not ready after {timeout} s")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def load_phase(base: str, pair: tuple[bytes, bytes], clients: int, duration: float) -> dict:
    """`clients` threads, each posting the pair back to back until `duration` is over."""
    results: list[tuple[int, float, bool]] = []  # status, seconds, answer acceptable
    lock = threading.Lock()
    stop_at = time.monotonic() + duration

    def client() -> None:
        with httpx.Client(timeout=300) as http:
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                r = http.post(
                    f"{base}/disparity",
                    files={
                        "left": ("l.png", pair[0], "image/png"),
                        "right": ("r.png", pair[1], "image/png"),
                    },
                )
                elapsed = time.perf_counter() - t0
                ok = r.status_code == 200 or (r.status_code == 503 and "retry-after" in r.headers)
                with lock:
                    results.append((r.status_code, elapsed, ok))
                if r.status_code == 503:
                    time.sleep(min(float(r.headers.get("retry-after", 1)), 1.0) * 0.1)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    started = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.monotonic() - started
    ok_latency = [s for status, s, _ in results if status == 200]
    counts: dict[int, int] = {}
    for status, _, _ in results:
        counts[status] = counts.get(status, 0) + 1
    return {
        "requests": len(results),
        "wall_s": wall,
        "status_counts": counts,
        "all_200_or_503_retry_after": all(ok for _, _, ok in results),
        "p50_ms": 1000 * percentile(ok_latency, 50) if ok_latency else None,
        "p95_ms": 1000 * percentile(ok_latency, 95) if ok_latency else None,
        "p99_ms": 1000 * percentile(ok_latency, 99) if ok_latency else None,
        "ok_per_s": len(ok_latency) / wall,
    }


def overhead_phase(base: str, pair_paths: tuple[Path, Path], args: argparse.Namespace) -> dict:
    """End-to-end /disparity time vs Predictor.predict on the same pair, calls interleaved
    (so both see the same background load), medians over --repeats; and the same calls
    against the model time the server itself measured for them (immune to load drift)."""
    import numpy as np
    from PIL import Image

    if str(REPO) not in sys.path:  # run as a script from a source checkout
        sys.path.insert(0, str(REPO))
    from model import Predictor, load_model

    raw = tuple(p.read_bytes() for p in pair_paths)
    left, right = (np.asarray(Image.open(p).convert("RGB")) for p in pair_paths)
    predictor = Predictor(
        load_model(args.checkpoint),
        device=args.device,
        precision="fp32",
        tile_overlap=0.7,
        tile_size=tuple(args.tile_size) if args.tile_size else None,
    )

    def timed(fn) -> float:
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    with httpx.Client(timeout=300) as http:

        def call() -> None:
            r = http.post(
                f"{base}/disparity",
                files={
                    "left": ("l.png", raw[0], "image/png"),
                    "right": ("r.png", raw[1], "image/png"),
                },
            )
            r.raise_for_status()
            np.load(io.BytesIO(base64.b64decode(r.json()["disparity"]["npy_base64"])))

        def alone() -> None:
            predictor.predict(left, right)

        call(), alone()  # warm-up
        model_before = model_seconds(http, base)
        pairs = [(timed(call), timed(alone)) for _ in range(args.repeats)]
        server_model_s = (model_seconds(http, base) - model_before) / args.repeats
    e2e_mean_s = statistics.fmean(e for e, _ in pairs)
    return {
        "e2e_ms": 1000 * statistics.median(e for e, _ in pairs),
        "predict_ms": 1000 * statistics.median(a for _, a in pairs),
        "overhead_pct": 100 * (statistics.median(e / a for e, a in pairs) - 1),
        "server_model_ms": 1000 * server_model_s,
        "overhead_vs_server_model_pct": 100 * (e2e_mean_s / server_model_s - 1),
        "image": f"{left.shape[1]}x{left.shape[0]}",
        "repeats": args.repeats,
    }


def model_seconds(http: httpx.Client, base: str) -> float:
    """Total model time the server has spent on /disparity so far (from /metrics)."""
    for line in http.get(f"{base}/metrics").text.splitlines():
        if line.startswith('unitt_inference_seconds_sum{kind="disparity"}'):
            return float(line.split()[-1])
    return 0.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--url", help="an already running server (skips the overhead part)")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of load")
    parser.add_argument(
        "--pair", nargs=2, type=Path, default=DEFAULT_PAIR, metavar=("LEFT", "RIGHT")
    )
    parser.add_argument("--checkpoint", default=None, help="default: the embedded model")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--tile-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    parser.add_argument(
        "--queue-size", type=int, default=4, help="server queue (when started here)"
    )
    parser.add_argument("--repeats", type=int, default=5, help="calls per median in part 2")
    parser.add_argument("--workdir", default="/tmp/unitt-bench")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)

    proc = None
    base = args.url
    if base is None:
        port = free_port()
        proc = start_server(args, port)
        base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        pair = (args.pair[0].read_bytes(), args.pair[1].read_bytes())
        report = {
            "server": base,
            "clients": args.clients,
            "duration_s": args.duration,
            "load": load_phase(base, pair, args.clients, args.duration),
        }
        if proc is not None:
            report["overhead"] = overhead_phase(base, tuple(args.pair), args)
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    print_report(report, args.json)
    return 0 if report["load"]["all_200_or_503_retry_after"] else 1


def print_report(report: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report, indent=2))
        return
    load = report["load"]

    def fmt(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.0f} ms"

    print(
        f"{report['clients']} clients x {report['duration_s']:.0f} s "
        f"against {report['server']}/disparity"
    )
    print(
        f"  requests {load['requests']}  status {load['status_counts']}  "
        f"{load['ok_per_s']:.2f} ok/s"
    )
    print(
        f"  latency of 200s: p50 {fmt(load['p50_ms'])}  p95 {fmt(load['p95_ms'])}  "
        f"p99 {fmt(load['p99_ms'])}"
    )
    verdict = "yes" if load["all_200_or_503_retry_after"] else "NO"
    print(f"  every answer a 200 or a 503 with Retry-After: {verdict}")
    if "overhead" in report:
        o = report["overhead"]
        target = "within" if o["overhead_pct"] < 15 else "OVER"
        print(
            f"one call on {o['image']} (median of {o['repeats']}, interleaved): /disparity end to "
            f"end {o['e2e_ms']:.0f} ms vs Predictor.predict {o['predict_ms']:.0f} ms -> overhead "
            f"{o['overhead_pct']:.1f}% ({target} the 15% target)"
        )
        print(
            f"  the same calls vs the model time the server measured for them "
            f"({o['server_model_ms']:.0f} ms): overhead {o['overhead_vs_server_model_pct']:.1f}%"
        )


if __name__ == "__main__":
    sys.exit(main())
