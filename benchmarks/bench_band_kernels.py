"""The implicit step's banded LU factor and solve (dynamics/kernels/implicit_step.py band_factor,
band_solve) against two earlier forms of the same loops: bounded at the matrix's end (before
3161b47) and over the band's constant width, unrolled, reloading the pivot row and the solved
entries from memory (3161b47 to 4a423e9; now they are held in locals); prints a table.

One arm per thread, float64, a random diagonally dominant band of half width 7 (3N rows, 15
columns), N = 50 ... 400; microseconds per call, the median of 7 launches of 500 calls each, on one
thread (Warp's CPU backend). The three forms do the same arithmetic in the same order (results bit
for bit equal: checked here).

    .venv/bin/python benchmarks/bench_band_kernels.py [--nodes 50 100 200 400]
"""

import argparse
import time

import numpy as np
import warp as wp


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--calls", type=int, default=500)
    args = ap.parse_args(argv)

    from warp_softarm.dynamics.kernels.implicit_step import BAND, BAND_WIDTH, implicit_kernels
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    K = implicit_kernels("float64", 0)
    F64 = wp.float64

    @wp.func
    def bounded_factor(band: wp.array3d(dtype=F64), i: int, rows: int):
        for r0 in range(rows):
            inv = F64(1.0) / band[i, r0, BAND]
            last = wp.min(r0 + BAND, rows - 1)
            for r in range(r0 + 1, last + 1):
                f = band[i, r, r0 - r + BAND] * inv
                band[i, r, r0 - r + BAND] = f
                if f != F64(0.0):
                    for c in range(r0 + 1, last + 1):
                        band[i, r, c - r + BAND] = band[i, r, c - r + BAND] - f * band[i, r0, c - r0 + BAND]

    @wp.func
    def bounded_solve(band: wp.array3d(dtype=F64), i: int, rows: int, rhs: wp.array2d(dtype=F64)):
        for r in range(rows):
            s = rhs[i, r]
            for c in range(wp.max(0, r - BAND), r):
                s = s - band[i, r, c - r + BAND] * rhs[i, c]
            rhs[i, r] = s
        for rr in range(rows):
            r = rows - 1 - rr
            s = rhs[i, r]
            for c in range(r + 1, wp.min(r + BAND, rows - 1) + 1):
                s = s - band[i, r, c - r + BAND] * rhs[i, c]
            rhs[i, r] = s * (F64(1.0) / band[i, r, BAND])

    @wp.func
    def width_factor(band: wp.array3d(dtype=F64), i: int, rows: int):
        for r0 in range(rows):
            inv = F64(1.0) / band[i, r0, BAND]
            for dr in range(1, wp.static(BAND + 1)):
                r = r0 + dr
                if r < rows:
                    f = band[i, r, BAND - dr] * inv
                    band[i, r, BAND - dr] = f
                    if f != F64(0.0):
                        for dc in range(1, wp.static(BAND + 1)):
                            band[i, r, BAND + dc - dr] = band[i, r, BAND + dc - dr] - f * band[i, r0, BAND + dc]

    @wp.func
    def width_solve(band: wp.array3d(dtype=F64), i: int, rows: int, rhs: wp.array2d(dtype=F64)):
        for r in range(rows):
            s = rhs[i, r]
            for k in range(wp.static(BAND)):
                dc = BAND - k
                if r - dc >= 0:
                    s = s - band[i, r, BAND - dc] * rhs[i, r - dc]
            rhs[i, r] = s
        for rr in range(rows):
            r = rows - 1 - rr
            s = rhs[i, r]
            for dc in range(1, wp.static(BAND + 1)):
                if r + dc < rows:
                    s = s - band[i, r, BAND + dc] * rhs[i, r + dc]
            rhs[i, r] = s * (F64(1.0) / band[i, r, BAND])

    @wp.kernel
    def factors(band: wp.array3d(dtype=F64), src: wp.array3d(dtype=F64), calls: int, rows: int, form: int):
        i = wp.tid()
        for k in range(calls):
            for r in range(rows):
                for c in range(BAND_WIDTH):
                    band[i, r, c] = src[i, r, c]
            if form == 2:
                K.band_factor(band, i, rows)
            elif form == 1:
                width_factor(band, i, rows)
            else:
                bounded_factor(band, i, rows)

    @wp.kernel
    def copies(band: wp.array3d(dtype=F64), src: wp.array3d(dtype=F64), calls: int, rows: int):
        i = wp.tid()
        for k in range(calls):
            for r in range(rows):
                for c in range(BAND_WIDTH):
                    band[i, r, c] = src[i, r, c]

    @wp.kernel
    def solves(band: wp.array3d(dtype=F64), rhs: wp.array2d(dtype=F64), calls: int, rows: int, form: int):
        i = wp.tid()
        for k in range(calls):
            if form == 2:
                K.band_solve(band, i, rows, rhs)
            elif form == 1:
                width_solve(band, i, rows, rhs)
            else:
                bounded_solve(band, i, rows, rhs)

    def per_call(kernel, inputs):
        wp.launch(kernel, 1, inputs[:2] + [1] + inputs[3:])
        wp.synchronize()
        ts = []
        for _ in range(7):
            t0 = time.perf_counter()
            wp.launch(kernel, 1, inputs)
            wp.synchronize()
            ts.append(time.perf_counter() - t0)
        return np.median(ts) / args.calls * 1e6

    print(f"one arm, float64, {args.calls} calls a launch, median of 7 launches (us per call)\n")
    print("| N | rows | factor: bounded | width loop | locals | locals / width loop | solve: bounded | width loop | "
          "locals | locals / width loop | equal |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for n in args.nodes:
        rows = 3 * n
        A = rng.normal(size=(1, rows, BAND_WIDTH)) * 0.05
        A[0, :, BAND] = 4.0
        for r in range(rows):   # the band's unused corners are 0, as assemble_jacobian leaves them
            for c in range(BAND_WIDTH):
                if not 0 <= r + c - BAND < rows:
                    A[0, r, c] = 0.0
        src = wp.array(A, dtype=F64)
        band = wp.zeros_like(src)
        copy = per_call(copies, [band, src, args.calls, rows])
        f, lu = [], []
        for form in range(3):
            f.append(per_call(factors, [band, src, args.calls, rows, form]) - copy)
            lu.append(band.numpy().copy())
        equal = all(np.array_equal(lu[0], x) for x in lu[1:])
        b0 = rng.normal(size=(1, rows))
        sv, xs = [], []
        for form in range(3):
            rhs = wp.array(b0, dtype=F64)
            wp.launch(solves, 1, [band, rhs, 1, rows, form])
            xs.append(rhs.numpy().copy())
            sv.append(per_call(solves, [band, rhs, args.calls, rows, form]))
        equal = equal and all(np.array_equal(xs[0], x) for x in xs[1:])
        print(f"| {n} | {rows} | {f[0]:.1f} | {f[1]:.1f} | {f[2]:.1f} | {f[1] / f[2]:.2f}x | {sv[0]:.1f} | {sv[1]:.1f} | "
              f"{sv[2]:.1f} | {sv[1] / sv[2]:.2f}x | {'yes' if equal else 'NO'} |", flush=True)

if __name__ == "__main__":
    main()
