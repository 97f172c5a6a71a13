"""The transport's fit resolution chosen by measurement: build time against RMS from Mitsuba (issue #15).

For each configuration (N directions; sub-pixel sampling: ``spp=S`` stratified samples in every
pixel, or ``4>16``, `build_transport`'s adaptive sampling from 4 to 16) and each scene, the
transport is built without the cache, best of ``--repeats`` (2) builds, wall seconds and CPU
seconds (``time.process_time``: user + system, both threads), with the 1-minute load average
before and after. The last build's image of each probe,

    I = Σ_k x_k T[:, k],   x = envmap_to_weights(probe, ω)      (DESIGN.md §2 step 3)

is scored against Mitsuba's direct-light render of the same scene and probe (mean of two seeds,
1024 spp each, ``--cache DIR`` keeps them) with the paper's RMS (DESIGN.md §1: geometry pixels,
three channels, Mitsuba's maximum there at 255): the same comparison as
``bench_reference_agreement.py``, whose helpers this script uses.

Prints, per configuration: mean and worst RMS over scenes × probes; mean and worst-scene build
wall time; mean CPU time and CPU / 2 (the build on two idle cores); then the Pareto frontier
(no other configuration has both a lower mean RMS and a lower worst-scene wall time); then the
winner, the lowest mean RMS among the configurations whose worst-scene wall time is within
``--budget`` seconds (10). The wall time is what a user waits; on a shared machine it carries the
other jobs, so the winner under the CPU / 2 time is printed beside it.

Scenes: the builtin teacup, table-chairs and chair1 at 128². Probes: the four bundled 256×128
copies in sparselight/data (``--probe-dir`` for others). Grid: N ∈ {500, 977, 1500, 2000, 3000} ×
{spp=4, 4>16, spp=16}, and N = 4000 at spp=4 and 4>16 (N = 4000 at spp 16 takes ~3 min a scene).
Run::

    nice -n 5 python benchmarks/bench_defaults.py --cache DIR [--budget 10] [--json FILE]
    python benchmarks/bench_defaults.py --quick      # 64², one scene, two configurations

Measured 2026-12-24 (commit a0d882a, llvm_ad_rgb, Mitsuba 3.9) with ``--cache DIR``, ``nice -n 5``, on two
cores shared with other agents' jobs: load average 3.0–6.6, so the builds mostly got one core (CPU ≈
wall) and the wall times are up to twice what two idle cores give. The run took 3031 s, 7 min of it
Mitsuba. Mean and worst RMS over the 12 cases (Mitsuba noise per render 0.91 mean, 1.55 worst);
wall and CPU seconds mean and worst over the three scenes (the teacup is the slowest for every
configuration)::

    config         RMS mean  worst  wall s  worst  CPU s  CPU/2  worst       load
    N=500 spp=4        7.66  12.59     3.7    5.6    3.6    1.8    2.8  3.9-6.0
    N=500 4>16         6.86  11.91     7.1    9.1    7.0    3.5    4.5  3.9-5.9
    N=500 spp=16       6.77  11.69    14.1   21.1   13.9    7.0   10.4  3.8-5.7
    N=977 spp=4        6.63  10.80     6.5   10.0    6.4    3.2    5.0  3.8-5.8
    N=977 4>16         5.69   9.85    12.4   16.9   12.2    6.1    8.3  3.9-5.8
    N=977 spp=16       5.58   9.78    22.0   28.5   25.5   12.7   19.8  4.0-5.8
    N=1500 spp=4       5.73   9.58     8.1    8.5   10.5    5.2    8.0  3.2-5.7
    N=1500 4>16        4.62   8.60    14.8   16.7   17.9    8.9   11.4  3.2-5.8
    N=1500 spp=16      4.54   8.54    31.4   39.4   37.6   18.8   29.3  3.0-5.8
    N=2000 spp=4       5.69   9.60    12.8   18.9   12.8    6.4    9.5  3.5-5.5
    N=2000 4>16        4.55   8.55    21.1   27.8   20.9   10.5   13.8  3.7-5.5
    N=2000 spp=16      4.47   8.49    47.1   75.7   47.5   23.8   37.4  3.8-5.8
    N=3000 spp=4       4.67   6.85    19.2   30.8   19.2    9.6   15.4  4.5-5.8
    N=3000 4>16        3.28   5.51    32.9   43.7   32.5   16.2   21.6  4.6-5.7
    N=3000 spp=16      3.16   5.45    81.2  120.7   80.4   40.2   59.8  5.3-5.7
    N=4000 spp=4       4.43   6.11    30.1   47.3   29.8   14.9   23.5  4.9-5.7
    N=4000 4>16        2.94   4.17    52.3   69.9   51.5   25.8   34.6  4.1-6.6

    Pareto frontier (worst-scene wall s, mean RMS): N=500 spp=4 5.6 s 7.66 · N=1500 spp=4 8.5 s 5.73 ·
    N=1500 4>16 16.7 s 4.62 · N=2000 4>16 27.8 s 4.55 · N=1500 spp=16 39.4 s 4.54 ·
    N=3000 4>16 43.7 s 3.28 · N=4000 4>16 69.9 s 2.94
    Winner (wall, <= 10 s): N=1500 spp=4, RMS 5.73 mean, 9.58 worst; 8.5 s wall, 8.0 s CPU/2
    With the 2-core ideal (CPU/2 <= 10 s) instead: N=2000 spp=4, RMS 5.69

The teacup's N = 1500 spp 4 build (8.5 s wall, 16.0 s CPU) ran when the load fell to 3.2 and got
both cores; its N = 977 build, at load 3.9, got one (10.0 s wall, 9.9 s CPU). Timed again on the
teacup alone at load 4.6–5.7 (``--scenes teacup --configs 977:4 1500:4 2000:4 977:4>16 1500:4>16
--repeats 3``), wall s (CPU/2): N = 977 spp 4 13.3 (6.6), N = 1500 spp 4 20.0 (9.8), N = 2000 spp 4
23.2 (11.4), N = 977 4>16 18.9 (9.4), N = 1500 4>16 28.2 (14.0): at that load nothing from N = 977
up fits 10 s of wall time, and the CPU/2 winner is N = 1500 spp 4. N = 1500 spp 4 wins the first
run on wall time and the second on CPU/2, and fits CPU/2 ≤ 10 s in both; N = 2000 gains 0.04 RMS.
Adaptive sampling pays above the budget (N = 1500: 5.73 → 4.62 at 1.7× the CPU time; spp 16 adds
0.08 more at 3.6×). RMS is not monotonic in N at a fixed spp (the teacup at spp 4: 4.88 at N = 500,
5.00 at 977): where a probe's sun falls between the Fibonacci directions changes with N.
"""

import argparse
import json
import os
import sys
import time
from importlib.resources import files
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _shared import probe_files  # noqa: E402
from bench_reference_agreement import (  # noqa: E402
    load_probe,
    log,
    mitsuba_render,
    rms255,
    sampling,
    scenes,
    timed_build,
)

from sparselight import reference  # noqa: E402
from sparselight.envmap import envmap_to_weights  # noqa: E402

BUNDLED_PROBES = Path(str(files("sparselight") / "data"))
SAMPLINGS = ((4, None), (4, 16), (16, None))  # (spp, adaptive_spp)
GRID = [(n, *s) for n in (500, 977, 1500, 2000, 3000) for s in SAMPLINGS] + [(4000, 4, None), (4000, 4, 16)]


def parse_config(text):
    """ "977:4" → (977, 4, None); "977:4>16" → (977, 4, 16)."""
    n, _, samples = text.partition(":")
    spp, _, adaptive = samples.partition(">")
    return int(n), int(spp), int(adaptive) if adaptive else None


def label(config):
    n, spp, adaptive_spp = config
    return f"N={n} {sampling(spp, adaptive_spp)}"


def best_build(scene, config, repeats):
    """Best of ``repeats`` uncached builds: (the last transport, best wall s, best CPU s, [load before, after])."""
    n, spp, adaptive_spp = config
    load = [os.getloadavg()[0]]
    wall = cpu = float("inf")
    transport = None
    for _ in range(repeats):
        del transport  # one transport in memory at a time
        transport, t, c = timed_build(scene, n, spp, adaptive_spp=adaptive_spp)
        wall, cpu = min(wall, t), min(cpu, c)
    load.append(os.getloadavg()[0])
    return transport, wall, cpu, load


def summarise(rows, timings, configs):
    """Per configuration: mean and worst RMS over scenes × probes, mean and worst-scene wall s, mean CPU s, loads."""
    out = []
    for config in configs:
        rms = [r["rms"] for r in rows if r["config"] == label(config)]
        t = [t for t in timings if t["config"] == label(config)]
        if not rms:
            continue
        out.append(
            {
                "config": label(config),
                "rms_mean": float(np.mean(rms)),
                "rms_worst": float(np.max(rms)),
                "wall_mean": float(np.mean([x["wall"] for x in t])),
                "wall_worst": float(np.max([x["wall"] for x in t])),
                "cpu_mean": float(np.mean([x["cpu"] for x in t])),
                "cpu_worst": float(np.max([x["cpu"] for x in t])),
                "load": [min(x["load"][0] for x in t), max(max(x["load"]) for x in t)],
            }
        )
    return out


def dominates(o, s, time_key):
    """Whether ``o`` is no worse than ``s`` on mean RMS and ``time_key``, and better on one."""
    no_worse = o["rms_mean"] <= s["rms_mean"] and o[time_key] <= s[time_key]
    return no_worse and (o["rms_mean"] < s["rms_mean"] or o[time_key] < s[time_key])


def frontier(summary, time_key):
    """The configurations that no other dominates on mean RMS and ``time_key``, fastest first."""
    kept = [s for s in summary if not any(dominates(o, s, time_key) for o in summary)]
    return sorted(kept, key=lambda s: s[time_key])


def winner(summary, time_key, budget, scale=1.0):
    """The lowest mean RMS among the configurations whose ``time_key`` × ``scale`` is ≤ budget (None if none is)."""
    within = [s for s in summary if s[time_key] * scale <= budget]
    return min(within, key=lambda s: s["rms_mean"]) if within else None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=128, help="image width and height (default 128)")
    parser.add_argument("--scenes", nargs="+", default=["teacup", "table-chairs", "chair1"], help="builtin scenes")
    parser.add_argument(
        "--configs",
        nargs="+",
        type=parse_config,
        default=GRID,
        metavar="N:S[>A]",
        help="configurations, e.g. 977:4 (spp 4) or 977:4>16 (adaptive 4 -> 16); default the grid above",
    )
    parser.add_argument(
        "--probe-dir", type=Path, default=BUNDLED_PROBES, help="folder of probes (default the bundled ones)"
    )
    parser.add_argument("--mitsuba-spp", type=int, default=1024, help="Mitsuba samples per pixel per seed")
    parser.add_argument("--repeats", type=int, default=2, help="uncached builds per configuration and scene (best of)")
    parser.add_argument("--budget", type=float, default=10.0, help="worst-scene build wall seconds allowed (10)")
    parser.add_argument("--cache", default=None, help="folder to keep the Mitsuba renders in between runs")
    parser.add_argument("--json", default=None, help="also write the rows, timings and summary as JSON here")
    parser.add_argument("--quick", action="store_true", help="smoke run: 64², teacup, N=250 spp=4 and 4>16, 64 spp")
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.scenes, args.mitsuba_spp = 64, ["teacup"], 64
        args.configs = [(250, 4, None), (250, 4, 16)]

    t_start = time.perf_counter()
    log(f"Mitsuba variant: {reference.mitsuba_variant()}; load average {os.getloadavg()[0]:.2f} at start")
    probes = {p.name: load_probe(p) for p in probe_files(args.probe_dir)}
    rows, timings, noise = [], [], []
    for scene in scenes(args.size, args.scenes):
        log(f"\n== {scene!r}")
        refs = {}
        for name, env in probes.items():
            t0 = time.perf_counter()
            a, b = (mitsuba_render(scene, name, env, args.mitsuba_spp, seed, args.cache) for seed in (0, 1))
            refs[name] = (a, b, 0.5 * (a + b))
            log(f"  mitsuba {name}: 2 × {args.mitsuba_spp} spp, {time.perf_counter() - t0:.1f} s")
        for config in args.configs:
            transport, wall, cpu, load = best_build(scene, config, args.repeats)
            timings.append({"scene": scene.name, "config": label(config), "wall": wall, "cpu": cpu, "load": load})
            refined = f", {transport.refined_share:.1%} refined" if config[2] else ""
            log(
                f"  {label(config)}: {wall:.1f} s wall, {cpu:.1f} s CPU (best of {args.repeats}{refined}; "
                f"load {load[0]:.1f} -> {load[1]:.1f})"
            )
            for name, env in probes.items():
                a, b, ref = refs[name]
                ours = transport.render_weights(envmap_to_weights(env, transport.omega))
                rows.append(
                    {
                        "scene": scene.name,
                        "probe": name,
                        "config": label(config),
                        "rms": rms255(ours, ref, transport.pixel_index),
                    }
                )
                if config == args.configs[0]:
                    pix = transport.pixel_index
                    noise.append(rms255(a.reshape(-1, 3)[pix], b, pix, ref) / np.sqrt(2.0))
            del transport

    # -- tables --------------------------------------------------------------------------------
    summary = summarise(rows, timings, args.configs)
    n_cases = len(rows) // max(len(summary), 1)
    print(
        f"\nTransport image vs Mitsuba ({args.mitsuba_spp} spp × 2 seeds), {args.size}², {len(args.scenes)} scenes × "
        f"{len(probes)} probes; RMS on the 255 scale over the {n_cases} cases; build uncached, best of {args.repeats}, "
        "mean and worst over the scenes"
    )
    head = (
        f"{'config':<14} {'RMS mean':>8} {'worst':>6} {'wall s':>7} {'worst':>6} {'CPU s':>6} {'CPU/2':>6} "
        f"{'worst':>6} {'load':>10}"
    )
    print(head)
    print("-" * len(head))
    for s in summary:
        print(
            f"{s['config']:<14} {s['rms_mean']:8.2f} {s['rms_worst']:6.2f} "
            f"{s['wall_mean']:7.1f} {s['wall_worst']:6.1f} "
            f"{s['cpu_mean']:6.1f} {s['cpu_mean'] / 2:6.1f} {s['cpu_worst'] / 2:6.1f} "
            f"{s['load'][0]:4.1f}-{s['load'][1]:.1f}"
        )
    print(
        f"Mitsuba noise of one render, RMS(seed0 − seed1)/√2: mean {np.mean(noise):.2f}, worst {np.max(noise):.2f} "
        "(the two-seed reference carries 1/√2 of it). CPU/2: the CPU time on two idle cores; load: the 1-minute "
        "load average before and after the builds (lowest, highest)."
    )

    print("\nPer scene: mean RMS over the probes, build wall s (CPU s)")
    names = list(dict.fromkeys(t["scene"] for t in timings))
    head = f"{'config':<14} " + " ".join(f"{n:>22}" for n in names)
    print(head)
    print("-" * len(head))
    for config in args.configs:
        cells = []
        for n in names:
            rms = np.mean([r["rms"] for r in rows if (r["scene"], r["config"]) == (n, label(config))])
            t = next(t for t in timings if (t["scene"], t["config"]) == (n, label(config)))
            cells.append(f"{rms:6.2f} {t['wall']:6.1f} ({t['cpu']:5.1f})")
        print(f"{label(config):<14} " + " ".join(f"{c:>22}" for c in cells))

    print("\nPareto frontier, mean RMS against worst-scene build wall time (fastest first)")
    for s in frontier(summary, "wall_worst"):
        print(f"  {s['config']:<14} {s['wall_worst']:6.1f} s  RMS {s['rms_mean']:.2f} (worst {s['rms_worst']:.2f})")
    loads = [x for t in timings for x in t["load"]]
    best = winner(summary, "wall_worst", args.budget)
    ideal = winner(summary, "cpu_worst", args.budget, 0.5)
    print(
        f"\nWinner (lowest mean RMS with worst-scene build wall time <= {args.budget:g} s; wall time, at load "
        f"{min(loads):.1f}-{max(loads):.1f} on {os.cpu_count()} cores):"
    )
    print(
        f"  {best['config']}: RMS {best['rms_mean']:.2f} mean, {best['rms_worst']:.2f} worst; "
        f"{best['wall_worst']:.1f} s wall, {best['cpu_worst'] / 2:.1f} s CPU/2 (worst scene)"
        if best
        else "  none: every configuration's worst-scene build exceeds the budget"
    )
    print(
        f"With the 2-core ideal (worst-scene CPU/2 <= {args.budget:g} s) instead: "
        + (f"{ideal['config']}, RMS {ideal['rms_mean']:.2f}" if ideal else "none")
    )
    print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "timings": timings, "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
