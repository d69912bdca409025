"""Why the compiled CPU rasterizer is C++ and not numba: the forward compositing in both.

    .venv/bin/pip install numba && .venv/bin/python benchmarks/bench_numba.py [--write]

The same binned scenes (``omnimap bench rasterizer``'s random scenes, projected and binned by
the cpu_kernel plugin) are composited front to back (rgb, depth, transmittance) by the C++
kernel's ``omnimap_forward`` and by a numba ``@njit(parallel=True)`` version of the same rules,
written the way numba code usually is: one pixel at a time over its tile's depth-sorted list,
``prange`` over tiles. Forward only: the backward walks the same lists the same way. numba is
not a dependency of omnimap; this script is the measurement behind the choice.
``--write`` replaces this benchmark's section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import math
import numba
import numpy as np
import torch
from omnimap_plugins.rasterizers import cpu_kernel

from omnimap_apps.bench import median_ms, random_scene
from results import commit, machine, write_section

ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_STOP = 1.0 / 255.0, 0.99, 1e-4


@numba.njit(parallel=True, cache=True)
def composite(means2d, conics, opacities, colors, depths, offsets, ids, width, height, tile, rgb, depth_out, T_out):
    tiles_x = (width + tile - 1) // tile
    tiles_y = (height + tile - 1) // tile
    for t in numba.prange(tiles_x * tiles_y):
        x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
        for py in range(y0, min(y0 + tile, height)):
            for px in range(x0, min(x0 + tile, width)):
                T, r, g, b, d = np.float32(1.0), np.float32(0.0), np.float32(0.0), np.float32(0.0), np.float32(0.0)
                for k in range(offsets[t], offsets[t + 1]):
                    i = ids[k]
                    dx, dy = np.float32(px) - means2d[i, 0], np.float32(py) - means2d[i, 1]
                    power = np.float32(-0.5) * (conics[i, 0] * dx * dx + conics[i, 2] * dy * dy) - conics[i, 1] * dx * dy
                    if power > 0:
                        continue
                    alpha = min(np.float32(MAX_ALPHA), opacities[i] * np.exp(power))
                    if alpha < np.float32(ALPHA_THRESHOLD):
                        continue
                    next_T = T * (np.float32(1.0) - alpha)
                    if next_T < np.float32(TRANSMITTANCE_STOP):
                        break
                    w = alpha * T
                    r += w * colors[i, 0]
                    g += w * colors[i, 1]
                    b += w * colors[i, 2]
                    d += w * depths[i]
                    T = next_T
                rgb[py, px, 0], rgb[py, px, 1], rgb[py, px, 2] = r, g, b
                depth_out[py, px], T_out[py, px] = d, T


def binned(n: int, width: int, height: int, tile: int, threads: int):
    gaussians, camera = random_scene(n, width, height)
    p = cpu_kernel.project_gaussians_compiled(gaussians, camera, threads)
    library = cpu_kernel._library()[0]
    means2d, conics, opacities, colors, depths, radii = (t.detach().contiguous() for t in
                                                         (p.means2d, p.conics, p.opacities, p.colors, p.depths, p.radii))
    tiles = math.ceil(width / tile) * math.ceil(height / tile)
    boxes, order = torch.empty((n, 4), dtype=torch.int32), torch.empty(n, dtype=torch.int32)
    offsets = torch.empty(tiles + 1, dtype=torch.int64)
    ptr = cpu_kernel._ptr
    kept = library.omnimap_bin_prepare(n, ptr(means2d), ptr(conics), ptr(opacities), ptr(depths), ptr(radii), width,
                                       height, tile, threads, ptr(boxes), ptr(order), ptr(offsets))
    ids = torch.empty(int(offsets[-1]), dtype=torch.int32)
    library.omnimap_bin_fill(kept, ptr(order), ptr(boxes), width, height, tile, threads, ptr(offsets), ptr(ids))
    return library, (means2d, conics, opacities, colors, depths, boxes, offsets, ids)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true")
    args = parser.parse_args()
    threads, tile = torch.get_num_threads(), 16
    numba.set_num_threads(threads)
    lines = [f"Machine: {machine()}. Commit: {commit()}. numba {numba.__version__}, {threads} threads each; "
             "median of 5 after one warm-up call (numba's compile not counted).", "",
             "| Gaussians | image | C++ forward (ms) | numba forward (ms) | numba / C++ | max abs difference (rgb) |",
             "|---|---|---|---|---|---|"]
    for n, width, height in ((20000, 160, 120), (20000, 320, 240), (100000, 160, 120), (100000, 320, 240)):
        library, (means2d, conics, opacities, colors, depths, boxes, offsets, ids) = binned(n, width, height, tile, threads)
        ptr = cpu_kernel._ptr
        rgb, depth, T = torch.empty((height, width, 3)), torch.empty((height, width)), torch.empty((height, width))
        best, last = torch.empty((height, width), dtype=torch.int32), torch.empty((height, width), dtype=torch.int32)

        def cpp():
            library.omnimap_forward(ptr(means2d), ptr(conics), ptr(opacities), ptr(colors), ptr(depths), ptr(boxes),
                                    ptr(offsets), ptr(ids), width, height, tile, threads, ptr(rgb), ptr(depth), ptr(T),
                                    ptr(best), ptr(last))

        arrays = [t.numpy() for t in (means2d, conics, opacities, colors, depths, offsets, ids)]
        out = [np.empty((height, width, 3), np.float32), np.empty((height, width), np.float32), np.empty((height, width), np.float32)]

        def jit():
            composite(*arrays, width, height, tile, *out)

        cpp(), jit()  # warm-up (numba compiles here)
        cpp_ms, numba_ms = median_ms(cpp, 5), median_ms(jit, 5)
        difference = float(np.abs(out[0] - rgb.numpy()).max())
        lines.append(f"| {n} | {width}x{height} | {cpp_ms:.1f} | {numba_ms:.1f} | {numba_ms / cpp_ms:.1f}x | {difference:.1e} |")
        print(lines[-1], flush=True)
    section = "\n".join(lines)
    print(section)
    if args.write:
        write_section("bench_numba", "C++ or numba for the CPU rasterizer", section)


if __name__ == "__main__":
    main()
