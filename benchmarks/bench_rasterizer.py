"""Forward and forward+backward time of each available rasterizer (``omnimap bench rasterizer``).

    .venv/bin/python benchmarks/bench_rasterizer.py [--repeats 5] [--threads 2] [--write]

Random scenes of 20k and 100k Gaussians at 160x120 and 320x240 (see apps/bench.py);
``--write`` replaces this benchmark's section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse

import torch
from results import HERE, commit, machine, write_section

from omnimap_apps.bench import bench_rasterizer

NAME, TITLE = "rasterizer", "Rasterizer speed"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    section = f"Machine: {machine()}. Commit: {commit()}.\n\n{bench_rasterizer(repeats=args.repeats)}"
    print(section)
    if args.write:
        results = HERE / "RESULTS.md"
        text = results.read_text()
        if f"<!-- {NAME}:begin -->" not in text:
            # write_section would name the script after the section; name this one
            results.write_text(f"{text}\n## {TITLE}\n\n`benchmarks/bench_rasterizer.py --write`: `omnimap bench "
                               f"rasterizer` on this machine.\n\n<!-- {NAME}:begin -->\n<!-- {NAME}:end -->\n")
        write_section(NAME, TITLE, section)


if __name__ == "__main__":
    main()
