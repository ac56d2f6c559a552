"""Bundle the package's reference curves from a finished sweep store.

    rtdc-analysis sweep reference_curves -o refcurves-sweep --workers 1   # or seed_grid_reduced
    python examples/seed_grid_bundle.py refcurves-sweep/store.h5 [more stores …] [-o OUT.h5]
    python examples/seed_grid_bundle.py --quick -o OUT.h5   # re-bundle the bundled file (seconds)

Writes rtdc_analysis/data/reference_curves.h5 (default): the runs of
rtdc_analysis.refcurves.REFERENCE_SET with their measures and contours resampled to
96 points (rtdc_analysis.refcurves.bundle_reference_curves), then prints what it holds.
"""
from __future__ import annotations

import argparse

from rtdc_analysis import refcurves


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="*", help="sweep stores (OUT/store.h5) to take the runs from")
    ap.add_argument("-o", "--output", default=str(refcurves.BUNDLED_PATH),
                    help="output store (default: the package's bundled file)")
    ap.add_argument("--allow-missing", action="store_true",
                    help="bundle what is there instead of failing on a missing run")
    ap.add_argument("--quick", action="store_true",
                    help="take the runs from the package's bundled file (needs -o elsewhere)")
    args = ap.parse_args(argv)
    if args.quick and not args.stores:
        args.stores = [str(refcurves.BUNDLED_PATH)]
    if not args.stores:
        ap.error("name at least one store (or --quick)")
    if args.quick and str(args.output) == str(refcurves.BUNDLED_PATH):
        ap.error("--quick needs -o OUT.h5 (it must not rewrite the bundled file)")
    path = refcurves.bundle_reference_curves(args.stores, args.output,
                                             allow_missing=args.allow_missing)
    from rtdc_analysis.store import ReferenceStore

    runs = ReferenceStore(path).runs()
    cols = [c for c in ("run_id", "scene", "radius_um", "emodulus_pa", "viscosity_pa_s",
                        "mesh_level", "wall_time_s") if c in runs]
    print(runs[cols].to_string(index=False))
    print(f"{path}: {path.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
