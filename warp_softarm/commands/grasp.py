"""``softarm grasp``: static optimal grasping (paper Sec. 4, Tests 5-8).

The object is the preset's unless --object is given (circle: --center --radius; square:
--center --half-side; rectangle: --center --half-width --half-height; polygon: --vertices
"x1,y1;x2,y2;..."). The grasp weight is the preset's unless --weight-intervals "a:b,..." or
--weight-points "s1,s2" are given. Writes result.json (docs/conventions.md section 4 fields, with
min_signed_distance), arrays.npz and shape.png / curvature.png.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from warp_softarm.errors import InputError
from warp_softarm.commands.reach import _quiet_warp, add_shared_static_arguments, save_static_figures, static_setup


def add_object_arguments(parser, object_help: str) -> None:
    """The object and grasp-weight options (read by object_spec and weight_spec), for ``softarm
    grasp`` and ``softarm control``'s dynamic grasping."""
    parser.add_argument("--object", choices=("circle", "square", "rectangle", "polygon"), default=None,
                        help=object_help)
    parser.add_argument("--center", type=float, nargs=2, metavar=("X", "Y"), default=None, help="object center")
    parser.add_argument("--radius", type=float, default=None, help="circle radius")
    parser.add_argument("--half-side", type=float, default=None, help="square half side")
    parser.add_argument("--half-width", type=float, default=None, help="rectangle half width")
    parser.add_argument("--half-height", type=float, default=None, help="rectangle half height")
    parser.add_argument("--vertices", default=None, help='polygon vertices "x1,y1;x2,y2;..."')
    parser.add_argument("--weight-intervals", default=None, help='mu0 indicator intervals "a:b,c:d"')
    parser.add_argument("--weight-points", default=None, help='mu0 point masses "s1,s2"')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_shared_static_arguments(parser, "paper-test5")
    add_object_arguments(parser, "object type (default: the preset's)")


def _numbers(text, field, sep=","):
    try:
        return [float(x) for x in text.split(sep) if x.strip()]
    except ValueError:
        raise InputError(field, text, "expected numbers") from None


def object_spec(args, pre) -> dict:
    if args.object is None:
        spec = dict(pre["object"])
        if args.center is not None:
            spec["center"] = list(args.center)
        return spec
    center = list(args.center) if args.center is not None else list(pre["object"]["center"])
    if args.object == "circle":
        return {"type": "circle", "center": center, "radius": args.radius if args.radius is not None else 0.1}
    if args.object == "square":
        return {"type": "square", "center": center, "half_side": args.half_side if args.half_side is not None else 0.1}
    if args.object == "rectangle":
        if args.half_width is None or args.half_height is None:
            raise InputError("--half-width", args.half_width, "a rectangle needs --half-width and --half-height")
        return {"type": "rectangle", "center": center, "half_width": args.half_width,
                "half_height": args.half_height}
    if not args.vertices:
        raise InputError("--vertices", args.vertices, 'a polygon needs --vertices "x1,y1;x2,y2;..."')
    verts = []
    for part in args.vertices.split(";"):
        xy = _numbers(part, "--vertices")
        if len(xy) != 2:
            raise InputError("--vertices", args.vertices, f"vertex {part!r} is not x,y")
        verts.append(xy)
    return {"type": "polygon", "vertices": verts}


def weight_spec(args, pre) -> dict:
    if args.weight_intervals is None and args.weight_points is None:
        return pre["grasp_weight"]
    intervals = []
    for part in (args.weight_intervals or "").split(","):
        if part.strip():
            ab = _numbers(part, "--weight-intervals", ":")
            if len(ab) != 2:
                raise InputError("--weight-intervals", args.weight_intervals, f"{part!r} is not a:b")
            intervals.append(ab)
    points = _numbers(args.weight_points or "", "--weight-points")
    return {"intervals": intervals, "points": points}


def run(args, timer):
    from warp_softarm.statics.grasp import GraspWeight, object_from_spec, solve_grasp

    _quiet_warp()
    pre, params, tau = static_setup(args, "grasp")
    obj = object_from_spec(object_spec(args, pre), "--object")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        weight = GraspWeight.from_spec(weight_spec(args, pre))
        weight.node_weights(params)
    notes = [str(w.message) for w in caught]
    n_starts = args.starts or 8
    kw = dict(tau=tau, n_starts=n_starts, seed=args.seed, tol=args.tol, max_iterations=args.max_iterations,
              device=args.device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solve_grasp(params, obj, weight, **{**kw, "max_iterations": 0, "n_starts": 1})  # compile
        with timer:
            sol = solve_grasp(params, obj, weight, **kw)
    result = {**sol.summary(0), "preset": args.preset, "tau": tau, "seed": args.seed, "tol": args.tol,
              "object": object_spec(args, pre), "grasp_weight": {"intervals": [list(x) for x in weight.intervals],
                                                                  "points": list(weight.points)},
              "deactivate": [list(x) for x in params.deactivation], "curvature_bound": params.curvature_bound,
              "discretization": params.discretization,
              "penetration_depth": float(max(0.0, -sol.min_signed_distance[0])), "notes": notes}
    if not sol.converged[0]:
        result["failure"] = f"not converged: KKT residual {sol.kkt_residual[0]:.3e} > tol {args.tol:g}"
    if not args.no_figures:
        result["figures"] = save_static_figures(args.out, args.preset, sol, outline=obj.outline())
    if not args.no_recording:
        from warp_softarm.commands._recording import record_static

        result["recording"] = str(record_static(args.out, args.preset or "grasp", sol, outline=obj.outline()))
    arrays = sol.as_arrays()
    return result, arrays
