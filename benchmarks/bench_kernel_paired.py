"""The cpu_kernel rasterizer built from two sources, timed against each other in one process.

    .venv/bin/python benchmarks/bench_kernel_paired.py --against REV_OR_FILE [--rounds 15] [--repeats 3]
        [--sizes 100000x320x240,20000x320x240] [--training]

A busy or drifting machine moves a kernel's time by tens of percent within minutes, more than most
kernel changes gain; timing the two builds in separate runs then compares the machine's moods.
Here both are built (``compile_library``, each under its own name) and loaded into one process,
and each round renders the same scene forward + backward ``repeats`` times with one build and
then the other (the order alternating between rounds). The table's last column is the median over
rounds of each round's time ratio, this checkout's source over ``--against``'s.

``--against`` is a file or a git revision (its ``plugins/rasterizers/cpu_kernel.cpp``); its
exported functions must take the arguments this checkout's wrapper passes (checked by their
parameter counts: from commit cbaef25 on the compositing takes the background). The scenes are ``omnimap bench
rasterizer``'s, rendered with instance ids (the kernel then tracks each pixel's Gaussian of the
largest weight, as every source does); ``--training`` renders them without, as the training
does, which needs sources from commit 9fc9661 on (a null ``best`` skips that bookkeeping).
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from results import commit, machine

from omnimap_apps.bench import parse_sizes, random_scene
from omnimap_core.interfaces import Gaussians
from omnimap_core.native import compile_library
from omnimap_plugins.rasterizers import cpu_kernel

REPO = Path(__file__).resolve().parents[1]
KERNEL_PATH = "plugins/rasterizers/cpu_kernel.cpp"


def source_of(against: str, directory: Path) -> Path:
    if Path(against).is_file():
        return Path(against)
    text = subprocess.run(["git", "show", f"{against}:{KERNEL_PATH}"], cwd=REPO, capture_output=True, text=True)
    if text.returncode != 0:
        raise SystemExit(f"--against {against}: neither a file nor a revision with {KERNEL_PATH} ({text.stderr.strip()})")
    path = directory / "cpu_kernel_against.cpp"
    path.write_text(text.stdout)
    return path


def mismatched_functions(source: Path) -> list[str]:
    """The exported functions of a kernel source whose parameter count is not what the wrapper
    (``cpu_kernel.SIGNATURES``) passes, as "name (passed, defined)" (defined 0: not there)."""
    text = source.read_text()
    mismatched = []
    for name, (_, arguments) in cpu_kernel.SIGNATURES.items():
        match = re.search(rf"\b{name}\(([^)]*)\)\s*{{", text)
        defined = len(match.group(1).split(",")) if match else 0
        if defined != len(arguments):
            mismatched.append(f"{name} ({len(arguments)} passed, {defined} defined)")
    return mismatched


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--against", required=True, help="a cpu_kernel.cpp file or a git revision")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sizes", default="100000x320x240")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--training", action="store_true", help="render without instance ids")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as directory:
        builds = {}
        against = source_of(args.against, Path(directory))
        mismatched = mismatched_functions(against)
        if mismatched:
            raise SystemExit(f"--against {args.against}: its functions take other arguments than this checkout's wrapper "
                             f"passes: {', '.join(mismatched)}")
        for label, source in (("this checkout", cpu_kernel.SOURCE), (args.against, against)):
            library, reason = compile_library(f"omnimap_cpu_kernel_paired{len(builds)}", source, cpu_kernel.SIGNATURES)
            if reason:
                raise SystemExit(f"{label}: {reason}")
            builds[label] = library
    rasterizer = cpu_kernel.CpuKernelRasterizer()
    print(f"Machine: {machine()}. Commit: {commit()}, against {args.against}; {args.rounds} rounds of {args.repeats} "
          f"forward+backward renders per build, {'without' if args.training else 'with'} instance ids.\n")
    print("| Gaussians | image | this checkout (ms, median) | against (ms, median) | paired ratio (median) |")
    print("|---|---|---|---|---|")
    for n, width, height in parse_sizes(args.sizes):
        scene, camera = random_scene(n, width, height)
        leaves = {name: getattr(scene, name).clone().requires_grad_(True)
                  for name in ("means", "quats", "log_scales", "opacity_logits", "sh")}
        ids = None if args.training else torch.arange(1, n + 1)
        background = torch.zeros(3)

        def render_and_backward():
            out = rasterizer.render(Gaussians(**leaves, instance_ids=ids), camera, background)
            (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
            for leaf in leaves.values():
                leaf.grad = None

        times = {label: [] for label in builds}
        for round_ in range(args.rounds):
            for label in (list(builds) if round_ % 2 == 0 else list(builds)[::-1]):
                cpu_kernel._library = lambda library=builds[label]: (library, None)
                render_and_backward()  # warm
                start = time.perf_counter()
                for _ in range(args.repeats):
                    render_and_backward()
                times[label].append(1e3 * (time.perf_counter() - start) / args.repeats)
        ours, theirs = times.values()
        ratio = statistics.median(a / b for a, b in zip(ours, theirs))
        print(f"| {n} | {width}x{height} | {statistics.median(ours):.1f} | {statistics.median(theirs):.1f} | {ratio:.3f} |")


if __name__ == "__main__":
    main()
