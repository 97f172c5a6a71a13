"""Virtual-object insertion (`sparselight.insertion`) against Mitsuba renders of the augmented scene.

For each builtin scene and probe: the "photo" is Mitsuba 3's render of the scene (direct light,
``ldsampler``), a ball is added (on the plate beside the teacup; on the table top), and the truth
is Mitsuba's render of the scene with the ball, same probe, same sampler seed (so that pixels the
ball does not change carry the same noise in both). The lighting is recovered from the photo by
each method (on its default grid as 'recover' fits it, or ``--directions N`` for all; 2×2
sub-pixels) and the ball inserted by differential rendering. Printed per method, as the paper's
RMS (255 = the truth's maximum, all channels):

- **changed**: over the pixels the ball changes in the truth (its own and those of its shadows:
  |truth − photo| above 1% of that maximum);
- **all**: over every pixel.

Two references bracket the methods: the photo left as it is (no insertion), and the ball pasted
with the sparse method's shading but without its shadows (α R₁ + (1 − α) I).

    python benchmarks/bench_insertion.py [--size 128] [--directions N] [--mitsuba-spp 1024] [--probes DIR]
"""

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _shared import SHARED_PROBES, probes  # noqa: E402

from sparselight.insertion import changed_pixels, insert_objects  # noqa: E402
from sparselight.methods import get_method  # noqa: E402
from sparselight.metrics import rms255  # noqa: E402
from sparselight.reference import render_mitsuba  # noqa: E402
from sparselight.scene import Scene, SceneObject, builtin_scene  # noqa: E402
from sparselight.scenes.primitives import sphere  # noqa: E402
from sparselight.transport import build_transport  # noqa: E402

# (centre, radius) of the virtual ball, resting on a surface of each scene; a reddish albedo.
BALLS = {"teacup": ([-0.07, -0.05, 0.035], 0.025), "table-chairs": ([0.2, -0.15, 0.85], 0.1)}
BALL_ALBEDO = np.array([0.9, 0.3, 0.2])
METHODS = ("sh", "paper", "sparse")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--directions", type=int, help="one grid N for every method (default: each method's, as 'recover')")
    ap.add_argument("--mitsuba-spp", type=int, default=1024, help="a power of 4 (ldsampler)")
    ap.add_argument("--probes", type=Path, default=SHARED_PROBES)
    ap.add_argument("--cache", default=os.environ.get("SPARSELIGHT_CACHE_DIR") or True)
    args = ap.parse_args()
    probe_list, where = probes(args.probes)
    grids = {m: args.directions or get_method(m).default_directions for m in METHODS}
    n_text = ", ".join(f"{m} {n}" for m, n in grids.items())
    print(f"# Insertion against Mitsuba: {args.size}², N: {n_text}, Mitsuba {args.mitsuba_spp} spp, {where}\n")
    print(
        f"{'scene':<13} {'probe':<20} {'pixels':>6}  "
        + "  ".join(f"{m + ' changed/all':>20}" for m in ("no insertion", "no shadows") + METHODS)
    )
    totals = {}
    for name, (centre, radius) in BALLS.items():
        scene = builtin_scene(name, args.size, args.size)
        ball = SceneObject("ball", sphere(centre, radius, subdivisions=4), BALL_ALBEDO)
        augmented = Scene(scene.objects + (ball,), scene.camera, f"{name}+ball")
        transports = {n: build_transport(scene, n, 4, cache=args.cache) for n in set(grids.values())}
        for probe, env in probe_list:
            photo = render_mitsuba(scene, envmap=env, spp=args.mitsuba_spp, seed=0)
            truth = render_mitsuba(augmented, envmap=env, spp=args.mitsuba_spp, seed=0)
            changed = changed_pixels(photo, truth)
            results = {}
            for method in METHODS:
                transport = transports[grids[method]]
                lighting = get_method(method).fit(transport, transport.from_image(photo))
                out = insert_objects(photo, scene, lighting, [ball])
                results[method] = out.composite
                if method == "sparse":
                    a = out.alpha[..., None]
                    results["no shadows"] = a * out.after + (1.0 - a) * photo
            results["no insertion"] = photo
            row = []
            for key in ("no insertion", "no shadows") + METHODS:
                c, e = rms255(truth, results[key], changed), rms255(truth, results[key])
                totals.setdefault(key, []).append((c, e))
                row.append(f"{c:9.2f} / {e:8.2f}")
            print(f"{name:<13} {probe:<20} {int(changed.sum()):6d}  " + "  ".join(f"{r:>20}" for r in row))
    print(
        f"\n{'mean':<34} {'':6s}  "
        + "  ".join(
            f"{np.mean([c for c, _ in v]):9.2f} / {np.mean([e for _, e in v]):8.2f}".rjust(20) for v in totals.values()
        )
    )


if __name__ == "__main__":
    main()
