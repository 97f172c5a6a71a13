"""Batch recovery and out-of-core Gram products: throughput against one process, and memory (issue #18).

Part 1, frames per second on synthetic frames of a builtin scene (a sun at a random direction plus a
uniform sky, rendered with the scene's own transport and written as EXR):

- **batch**: `run_batch` on a LocalCluster of ``--workers`` processes (one thread each). Rate of
  the fitting phase (on a running cluster, from the first task submitted to the last row back; the
  transport built and scattered once before), with the CPU seconds the workers spent; and end to
  end, as the command runs (its own cluster started, the transport loaded and shipped).
- **loop**: the same per-frame work (`sparselight.batch.fit_frame`: read, fit, render for the RMS,
  write the lighting file) in a plain Python loop in this process, the transport in memory.
- **shell**: ``sparselight recover`` called once per frame by a shell loop (transport cached on
  disk): the start-up and I/O of every call included.

Goals: batch ≥ 1.7 × loop (fitting phase, 2 workers on 2 cores) and ≥ 5 × shell (end to end).

Part 2, out-of-core Gram throughput: TᵀT of a transport whose T is ``--oc-ratio`` (4) times the
memory bound given, computed (a) in core, `Transport.gram` on T in memory, and (b) out of core,
`BlockedTransport.accumulate_gram` reading the Zarr store block by block, each in a fresh
subprocess so that its peak resident memory (VmHWM) is its own; the peak of a subprocess that
only imports the same modules and opens the store is printed as the baseline. Throughput in rows of T per second.
Goal: out of core ≥ 0.5 × in core.

Every figure is the best of ``--repeat`` rounds; the load average is printed before and after
(the machine may be shared: compare the CPU seconds too when it was busy).

    python benchmarks/bench_batch.py [--scene teacup] [--size 96] [--frames 12] [--repeat 3]
"""

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_LOOP = 1.7
TARGET_SHELL = 5.0
TARGET_GRAM = 0.5


def _frames(tr, folder, n, seed):
    from sparselight.batch import Frame
    from sparselight.io import write_image
    from sparselight.lighting import Lighting

    rng = np.random.default_rng(seed)
    sky = np.zeros((1, 9))
    sky[0, 0] = 0.03 * np.sqrt(4 * np.pi)
    frames = []
    for i in range(n):
        el, az = np.radians(rng.uniform(20, 70)), rng.uniform(0, 2 * np.pi)
        sun = [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        path = folder / f"frame{i:03d}.exr"
        write_image(path, tr.to_image(Lighting(sky, [sun], [[1.0]]).render_on_grid(tr)))
        frames.append(Frame(path))
    return frames


def bench_frames(args, cache):
    from sparselight.batch import _job_key, fit_frame, run_batch
    from sparselight.scene import load_scene
    from sparselight.transport import build_transport

    scene = load_scene(args.scene, args.size, args.size)
    tr = build_transport(scene, args.directions, args.spp, cache=cache)
    _ = tr.projection
    tr.harmonic_images(2)
    work = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    frames = _frames(tr, work / "frames", args.frames, 0)
    spec = {"method": "sparse", "params": {}, "linear": False, "eight_bit": None}
    key_spec = {**spec, "n_directions": args.directions, "spp": args.spp}
    print(
        f"part 1: {args.scene} {args.size}², N = {args.directions}, spp {args.spp}, {tr.n_pixels} pixels, "
        f"{args.frames} frames, method sparse"
    )

    from distributed import Client

    from sparselight.batch import local_cluster

    loop, batch_fit, batch_all, shell = [], [], [], []
    with local_cluster(args.workers) as cluster, Client(cluster) as client:
        for r in range(args.repeat):
            out = work / f"loop{r}"
            (out / "lighting").mkdir(parents=True)
            t0, c0 = time.perf_counter(), time.process_time()
            for f in frames:
                key = _job_key(scene.content_hash, f, key_spec)
                row = fit_frame(tr, f, spec, out / "lighting" / f"{f.name}.json", key)
                assert row["status"] == "ok", row
            loop.append((time.perf_counter() - t0, time.process_time() - c0))

            # The fitting phase on a running cluster, with the CPU seconds its workers spent.
            cpu0 = sum(client.run(time.process_time).values())
            result = run_batch(
                scene,
                frames,
                work / f"fit{r}",
                n_directions=args.directions,
                spp=args.spp,
                cache=cache,
                scheduler=cluster.scheduler_address,
                log=lambda msg: None,
            )
            assert result.n_failed == 0
            cpu1 = sum(client.run(time.process_time).values())
            batch_fit.append((result.summary["cluster"]["fit_wall_s"], cpu1 - cpu0))

            # End to end, as the command runs: its own cluster started, the transport loaded and shipped.
            t0 = time.perf_counter()
            result = run_batch(
                scene,
                frames,
                work / f"batch{r}",
                n_directions=args.directions,
                spp=args.spp,
                cache=cache,
                n_workers=args.workers,
                log=lambda msg: None,
            )
            assert result.n_failed == 0
            batch_all.append(time.perf_counter() - t0)

    n_shell = min(args.shell_frames, len(frames))
    env = {**os.environ, "SPARSELIGHT_CACHE_DIR": str(cache)}
    for r in range(args.repeat):
        lines = [
            f"{sys.executable} -m sparselight.cli recover {args.scene} {f.image} --out {work}/shell_{f.name}.json "
            f"--size {args.size} {args.size} --directions {args.directions} --spp {args.spp} --quiet"
            for f in frames[:n_shell]
        ]
        t0 = time.perf_counter()
        subprocess.run(["bash", "-c", " && ".join(lines)], check=True, env=env)
        shell.append(time.perf_counter() - t0)
    shutil.rmtree(work)

    n = len(frames)
    loop_wall = min(w for w, _ in loop)
    rates = {
        "loop": n / loop_wall,
        "batch (fitting phase)": n / min(w for w, _ in batch_fit),
        "batch (end to end)": n / min(batch_all),
        "shell loop of recover": n_shell / min(shell),
    }
    for name, rate in rates.items():
        print(f"  {name:24s} {rate:7.2f} frames/s")
    loop_cpu, batch_cpu = min(c for _, c in loop), min(c for _, c in batch_fit)
    print(
        f"  CPU seconds per frame: loop {loop_cpu / n:.3f} (its tracing threads use up to 2 cores in the off-grid "
        f"refinement), batch workers {batch_cpu / n:.3f}: the batch's parallel speed-up on {args.workers} idle "
        f"cores would be about {args.workers * loop_cpu / batch_cpu:.2f}x"
    )
    vs_loop = rates["batch (fitting phase)"] / rates["loop"]
    vs_shell = rates["batch (end to end)"] / rates["shell loop of recover"]
    for name, ratio, goal in (("loop ", vs_loop, TARGET_LOOP), ("shell", vs_shell, TARGET_SHELL)):
        print(f"  batch / {name} = {ratio:.2f}x (goal >= {goal}) {'PASS' if ratio >= goal else 'FAIL'}")
    return {"rates": rates, "vs_loop": vs_loop, "vs_shell": vs_shell}


def _gram_child(mode, scene_name, size, n, spp, cache, limit):
    """Runs in a subprocess: time the Gram matrix once; print wall, CPU, rows and peak RSS as JSON."""
    from sparselight.scene import load_scene
    from sparselight.transport import Transport, build_transport
    from sparselight.transport.blocked import build_blocked_transport

    scene = load_scene(scene_name, size, size)
    if mode == "incore":
        tr = build_transport(scene, n, spp, cache=cache)  # T from the npz cache entry, into memory
        tr._cache_entry = None  # compute it, do not read the TᵀT stored beside the cache entry
        t0, c0 = time.perf_counter(), time.process_time()
        Transport.gram.func(tr)
    elif mode == "blocked":
        tr = build_blocked_transport(scene, n, spp, cache=cache, memory_limit=limit)  # opens the stored blocks
        tr.T[:1]  # zarr's codec pipeline and I/O threads start on the first read: outside the timing, as T's load is
        t0, c0 = time.perf_counter(), time.process_time()
        tr.accumulate_gram()
    else:  # baseline: the imports, the scene and the store opened (zarr loaded), nothing of T read
        build_blocked_transport(scene, n, spp, cache=cache, memory_limit=limit)
        tr, t0, c0 = None, time.perf_counter(), time.process_time()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(json.dumps({"wall": wall, "cpu": cpu, "rows": tr.n_pixels if tr else 0, "rss": _peak_rss()}))


def _peak_rss():
    """This process's peak resident memory in bytes: VmHWM (Linux). Not ``ru_maxrss``, which a child inherits
    from its parent across fork and exec."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # not Linux: KiB on most systems


def bench_gram(args, cache):
    from sparselight.scene import load_scene
    from sparselight.transport import build_transport
    from sparselight.transport.blocked import build_blocked_transport

    scene = load_scene(args.scene, args.oc_size, args.oc_size)
    tr = build_transport(scene, args.oc_directions, 1, cache=cache)
    limit = int(tr.T.nbytes / args.oc_ratio)
    bt = build_blocked_transport(scene, args.oc_directions, 1, cache=cache, memory_limit=limit)
    print(
        f"part 2: {args.scene} {args.oc_size}², N = {args.oc_directions}, spp 1: T is {tr.T.nbytes / 1e6:.0f} MB = "
        f"{args.oc_ratio:g} x the bound {limit / 1e6:.1f} MB; {-(-bt.n_pixels // bt.block_rows)} blocks of "
        f"{bt.block_rows} rows in {bt.path.name}"
    )
    del tr, bt
    modes = ("baseline", "incore", "blocked")
    runs = {mode: [] for mode in modes}
    for _ in range(args.repeat):  # the modes alternate, so that other jobs slow them alike
        for mode in modes:
            cmd = [
                sys.executable,
                __file__,
                "--_gram",
                mode,
                args.scene,
                str(args.oc_size),
                str(args.oc_directions),
                "1",
                str(cache),
                str(limit),
            ]
            child = subprocess.run(cmd, check=True, capture_output=True, text=True)
            runs[mode].append(json.loads(child.stdout.splitlines()[-1]))
    results = {
        mode: {
            "wall": min(r["wall"] for r in rs),
            "cpu": min(r["cpu"] for r in rs),
            "rows": rs[0]["rows"],
            "rss": min(r["rss"] for r in rs),
        }
        for mode, rs in runs.items()
    }
    base = results["baseline"]["rss"]
    for mode in ("incore", "blocked"):
        r = results[mode]
        print(
            f"  {mode:8s} {r['rows'] / r['wall'] / 1e3:8.1f} k rows/s  ({r['wall']:.3f} s wall, "
            f"{r['cpu']:.3f} s CPU), peak RSS {r['rss'] / 1e6:.0f} MB = baseline {base / 1e6:.0f} MB "
            f"+ {(r['rss'] - base) / 1e6:.0f} MB"
        )
    ratio = results["incore"]["wall"] / results["blocked"]["wall"]
    print(
        f"  out of core / in core throughput = {ratio:.2f}x (goal >= {TARGET_GRAM}) "
        f"{'PASS' if ratio >= TARGET_GRAM else 'FAIL'}; bound {limit / 1e6:.1f} MB, out-of-core peak above baseline "
        f"{(results['blocked']['rss'] - base) / 1e6:.1f} MB"
    )
    return {"ratio": ratio, "limit": limit, **results}


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--_gram":
        mode, scene, size, n, spp, cache, limit = sys.argv[2:9]
        _gram_child(mode, scene, int(size), int(n), int(spp), Path(cache), int(limit))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="teacup")
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--directions", type=int, default=977)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--shell-frames", type=int, default=4, help="frames of the shell loop (each call is slow)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--oc-size", type=int, default=192, help="image side of part 2")
    ap.add_argument("--oc-directions", type=int, default=500, help="N of part 2")
    ap.add_argument("--oc-ratio", type=float, default=4.0, help="T's size over the memory bound in part 2")
    ap.add_argument("--repeat", type=int, default=3, help="rounds, best of")
    ap.add_argument("--part", choices=["all", "frames", "gram"], default="all")
    args = ap.parse_args()
    cache = Path(os.environ.get("SPARSELIGHT_CACHE_DIR") or tempfile.mkdtemp(prefix="bench_batch_cache_"))
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start; best of {args.repeat}")
    if args.part in ("all", "frames"):
        bench_frames(args, cache)
    if args.part in ("all", "gram"):
        bench_gram(args, cache)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
