"""A stand-in for `python -m model.cli train` that follows its protocol, fast and torch-free.

Writes OUT/log.jsonl (one line per step), OUT/checkpoint.pt, and at the end copies
$FAKE_TRAINER_WEIGHTS to OUT/model.safetensors (and
OUT/model-ema.safetensors with ema_decay). SIGTERM: checkpoint, exit 130.
`--mode fail` exits 1 with a message; `--step-s` sets the time per step.
"""

import argparse
import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path

parser = argparse.ArgumentParser()
parser.add_argument("--config", required=True)
parser.add_argument("--out", required=True)
parser.add_argument("--resume", action="store_true")
parser.add_argument("--mode", default="ok")
parser.add_argument("--step-s", type=float, default=0.05)
args = parser.parse_args()
out = Path(args.out)
config = json.loads(Path(args.config).read_text())
steps = int(config.get("steps", 1000))
stop = False


def on_term(signum, frame):
    global stop
    stop = True


signal.signal(signal.SIGTERM, on_term)
if args.mode == "fail":
    print("error: dataset is broken, fix it", file=sys.stderr)
    sys.exit(1)
start = 0
if args.resume:
    start = json.loads((out / "checkpoint.pt").read_text())["step"]
with (out / "log.jsonl").open("a") as log:
    for step in range(start + 1, steps + 1):
        if stop:
            (out / "checkpoint.pt").write_text(json.dumps({"step": step - 1}))
            print(f"interrupted: stopped at step {step - 1}; resume with --resume", file=sys.stderr)
            sys.exit(130)
        time.sleep(args.step_s)
        log.write(
            json.dumps(
                {
                    "step": step,
                    "total_steps": steps,
                    "loss": 1.0 / step,
                    "disparity": 2.0 / step,
                    "epe": 3.0,
                    "lr": 1e-4,
                    "pairs_per_s": 10.0,
                    **(
                        {"val": {"epe": 2.0}, "val_ema": {"epe": 1.5}}
                        if step == steps and config.get("ema_decay")
                        else {}
                    ),
                }
            )
            + "\n"
        )
        log.flush()
        (out / "checkpoint.pt").write_text(json.dumps({"step": step}))
shutil.copy(os.environ["FAKE_TRAINER_WEIGHTS"], out / "model.safetensors")
if config.get("ema_decay"):
    shutil.copy(os.environ["FAKE_TRAINER_WEIGHTS"], out / "model-ema.safetensors")
print("done")
