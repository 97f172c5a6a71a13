"""The paper method's ℓ1 solve on the real reduced problem (Eq. 11), beside scikit-learn and cvxpy.

For the builtin teacup under a bundled probe (Mitsuba truth when installed, else the transport's own
image), at N ∈ {977, 3000} directions and 128² / 256² images, the PCA-reduced problem (A*, b*) of
`sparselight.methods.paper.PaperBasis` (image scaled to max 1, λ = 0.01, m by the "auto" rule) is
solved by our l1_ls reimplementation (Newton systems by Cholesky, the default, and by PCG as in the
original), scikit-learn's Lasso(positive=True) and cvxpy (Clarabel), timed in the same run (best of
--repeats, one BLAS thread as in `PaperMethod`). The paper: 11.8 s in MATLAB on a 1.73 GHz Core Duo
laptop; the target is well under 0.1 s. The image size changes only the basis work: m is capped at
N/2 either way, so the reduced problem has the same shape at 128² and 256².

    python benchmarks/bench_paper_solve.py [--sizes 128 256] [--directions 977 3000]
        [--solvers l1ls l1ls-pcg sklearn cvxpy] [--repeats 3]
"""

import argparse
import sys
import time
from pathlib import Path

from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).parent))
from bench_solvers import compare_solvers  # noqa: E402

from sparselight.envmap import bundled_probe, envmap_to_weights  # noqa: E402
from sparselight.methods.paper import PaperBasis  # noqa: E402
from sparselight.scene import builtin_scene  # noqa: E402
from sparselight.transport import build_transport  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--directions", type=int, nargs="+", default=[977, 3000])
    ap.add_argument("--probe", default="pedestrian_overpass")
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--solvers", nargs="+", default=["l1ls", "l1ls-pcg", "sklearn", "cvxpy"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    env = bundled_probe(args.probe)
    print(
        f"{'size':>5s} {'N':>5s} {'m':>5s} {'solver':>8s} {'time (s)':>9s} {'objective':>12s} {'excess':>9s} "
        f"{'KKT':>9s} {'status':>10s}"
    )
    for size in args.sizes:
        scene = builtin_scene("teacup", size, size)
        for n in args.directions:
            tr = build_transport(scene, n, args.spp)
            try:
                from sparselight.reference import render_mitsuba

                b = tr.from_image(render_mitsuba(scene, envmap=env, spp=256).mean(axis=2))
            except ImportError:
                b = tr.render_weights(envmap_to_weights(env, tr.omega).mean(axis=1))
            t0 = time.perf_counter()
            basis = PaperBasis(tr)
            m = basis.auto_components()
            A, y = basis.pca_problem(b / b.max(), m)
            t_basis = time.perf_counter() - t0
            with threadpool_limits(1, user_api="blas"):
                rows = compare_solvers(A, y, 0.01, repeats=args.repeats, solvers=args.solvers)
            for row in rows:
                print(
                    f"{size:5d} {n:5d} {m:5d} {row['solver']:>8s} {row['time_s']:9.3f} {row['objective']:12.6g} "
                    f"{row['excess']:9.2e} {row['kkt']:9.2e} {str(row['status']):>10s}"
                )
            print(f"{'':17s} basis (Gram, PCA, projection): {t_basis:.2f} s")


if __name__ == "__main__":
    main()
