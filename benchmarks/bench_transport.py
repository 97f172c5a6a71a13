"""Transport build throughput vs raw Embree occlusion throughput, measured in the same run.

Prints, for the builtin teacup and table-chairs at 256² with N = 1000 directions and spp 1 and 4:
the builder's rate in million shadow rays per second (rays counted: samples with n·ω > 0 and
non-zero albedo; the build time covers the camera rays and all of `trace_sources`, the
allocation of T included), the rate of embreex's occluded query alone on exactly those rays,
gathered beforehand into contiguous arrays and run over the same 2-thread pool (no masking, no
accumulation), their ratio, and PASS or FAIL against the target: builder ≥ 80% of raw.

Other jobs on the machine slow both alike only if they run at the same time, so each row repeats
builder and raw alternately (``--repeat`` times, the order swapped every round) and compares the
best wall time of each; the spread of the per-round ratios is printed beside it, and so is the
ratio of the best CPU times (user + system, both threads), which other jobs disturb less: where
it stands well above the wall ratio, the machine was busy, and the wall figures measure the load.

The raw queries pass the direction as a (1, 3) array, which embreex reuses for every ray: that is
the call the builder makes, and it runs as fast as a full (n, 3) direction array (measured here:
1.36 s against 1.37 s for 250 directions of the teacup at spp 1) with half the memory.

    python benchmarks/bench_transport.py [--size 256] [--directions 1000] [--repeat 5]
"""

import argparse
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from sparselight.scene import builtin_scene
from sparselight.sphere import fibonacci_hemisphere
from sparselight.transport._embree import THREADS, primary_samples, trace_sources

TARGET = 0.8  # builder rate / raw Embree rate (issue #2)


def raw_jobs(samples, omega):
    """Per direction, the rays the builder traces: contiguous float32 origins and the (1, 3) direction."""
    origin, normal, weight = samples["origin"], samples["normal"], samples["weight"]
    jobs = []
    for w in omega.astype(np.float32):
        lit = (normal @ w > 0) & (weight > 0)
        jobs.append((np.ascontiguousarray(origin[lit]), np.ascontiguousarray(w[None])))
    return jobs


def time_raw(tracer, jobs):
    """(wall, CPU) seconds for occlusion queries only, one task per direction over the builder's thread pool."""
    scene = tracer._scene
    t0, c0 = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(THREADS) as pool:
        list(pool.map(lambda job: scene.run(job[0], job[1], query="OCCLUDED"), jobs))
    return time.perf_counter() - t0, time.process_time() - c0


def time_build(scene, omega, spp, name):
    """(wall, CPU) seconds for a full build: camera rays, then `trace_sources`."""
    t0, c0 = time.perf_counter(), time.process_time()
    tracer, pixel_index, _, samples = primary_samples(scene, spp)
    T = trace_sources(tracer, samples, omega, len(pixel_index), spp, False, name)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    del T  # freed outside the timing, as raw Embree's results are
    return wall, cpu


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--directions", type=int, default=1000)
    ap.add_argument("--scenes", nargs="+", default=["teacup", "table-chairs"])
    ap.add_argument("--spp", nargs="+", type=int, default=[1, 4])
    ap.add_argument("--repeat", type=int, default=5, help="rounds of builder and raw, alternating (best of)")
    args = ap.parse_args()
    omega, _ = fibonacci_hemisphere(args.directions)
    print(
        f"{args.size}², N = {args.directions}, {THREADS} threads, best of {args.repeat}; load average "
        f"{os.getloadavg()[0]:.2f} at start"
    )
    print(
        f"{'scene':14s} {'spp':>4s} {'rays (M)':>9s} {'build (s)':>10s} {'build Mrays/s':>14s} {'raw Mrays/s':>12s} "
        f"{'ratio':>6s} {'rounds':>10s} {'cpu':>5s}  target {TARGET:.2f}"
    )
    failed = 0
    for name in args.scenes:
        scene = builtin_scene(name, args.size, args.size)
        for spp in args.spp:
            tracer, _, _, samples = primary_samples(scene, spp)
            jobs = raw_jobs(samples, omega)
            rays = sum(len(o) for o, _ in jobs)
            t_build, t_raw = [], []
            for r in range(args.repeat):
                for step in ("build", "raw") if r % 2 == 0 else ("raw", "build"):
                    if step == "build":
                        t_build.append(time_build(scene, omega, spp, name))
                    else:
                        t_raw.append(time_raw(tracer, jobs))
            del jobs
            (build, build_cpu), (raw, raw_cpu) = (np.min(t_build, axis=0), np.min(t_raw, axis=0))
            ratio = raw / build
            rounds = [r[0] / b[0] for r, b in zip(t_raw, t_build)]
            verdict = "PASS" if ratio >= TARGET else "FAIL"
            failed += verdict == "FAIL"
            print(
                f"{name:14s} {spp:4d} {rays / 1e6:9.1f} {build:10.2f} {rays / build / 1e6:14.1f} "
                f"{rays / raw / 1e6:12.1f} {ratio:6.2f} {min(rounds):5.2f}-{max(rounds):4.2f} "
                f"{raw_cpu / build_cpu:5.2f}  {verdict}",
                flush=True,
            )
    print(f"load average {os.getloadavg()[0]:.2f} at end; {failed} row(s) below target")


if __name__ == "__main__":
    main()
