"""The main job on idle cores and beside a competing CPU-bound process, with the cost of its state saves.

Runs ``omnimap run`` (the README's main job unless ``--overrides`` says otherwise) as a user
would, in a subprocess with the environment's own OpenMP settings (omnimap sets a passive wait
policy itself): once alone, once while ``python -c "while True: pass"`` occupies a core. Reports
the wall time of each, their ratio (issue target: <= 2), and the state saves recorded in
``timings.json`` (each checkpoint's seconds and MB, then the final state's).

    .venv/bin/python benchmarks/bench_busy_machine.py [--checkpoint-every 25] [--write]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import commit, machine, write_section

OMNIMAP = Path(sys.executable).with_name("omnimap")


def run_main_job(out: Path, overrides: list[str]) -> tuple[float, dict]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    start = time.perf_counter()
    done = subprocess.run([str(OMNIMAP), "run", *overrides, "mapping.progress_bar=false", f"output_dir={out}"],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"omnimap run failed:\n{done.stderr[-3000:]}")
    return wall, json.loads((out / "timings.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint-every", type=int, default=25)
    parser.add_argument("--overrides", nargs="*", default=[])
    parser.add_argument("--write", action="store_true", help="write the table into RESULTS.md")
    args = parser.parse_args()
    overrides = [*args.overrides, f"mapping.checkpoint_every={args.checkpoint_every}"]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        deadline = time.monotonic() + 600
        while os.getloadavg()[0] > 0.3 and time.monotonic() < deadline:  # let earlier work's load decay
            time.sleep(5)
        rows["idle"] = run_main_job(Path(tmp) / "idle", overrides)
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            rows["beside a busy process"] = run_main_job(Path(tmp) / "busy", overrides)
        finally:
            busy.kill()
    idle_wall = rows["idle"][0]
    lines = [f"Machine: {machine()}; commit {commit()}; `omnimap run {' '.join(overrides)}` (OMP_WAIT_POLICY as omnimap sets it).", "",
             "| cores | wall (s) | vs idle | frames/s | state saves: frames, s, MB |", "|---|---|---|---|---|"]
    for name, (wall, timings) in rows.items():  # the policy each run chose is in its omnimap.log
        saves = ", ".join(f"{s['frames']}: {s['seconds']:.2f} s {s['mb']:.0f} MB" for s in timings.get("state_saves", []))
        lines.append(f"| {name} | {wall:.0f} | {wall / idle_wall:.2f}x | {timings['frames_per_second']:.2f} | {saves} |")
    saves = rows["idle"][1].get("state_saves", [])
    total = sum(s["seconds"] for s in saves)
    lines += ["", f"State saves in the idle run: {len(saves)} ({len(saves) - 1} checkpoints + the final state), "
              f"{total:.1f} s in all = {100 * total / idle_wall:.1f} % of its wall time."]
    print("\n".join(lines))
    if args.write:
        write_section("bench_busy_machine", "Busy machine and state saves", "\n".join(lines))


if __name__ == "__main__":
    main()
