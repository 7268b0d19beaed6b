"""``softarm paper``: everything the paper shows, plus a reachability map, and report.md.

The job composes the other subcommands, each run in-process into its own sub-folder of --out
(test1..test8, dynamic-test2, reachability-map), so each part leaves the same result.json,
arrays.npz and figures as when run alone. A part whose result.json is already there (from an
earlier, interrupted run with the same --out) is reused unless --force is given: rerunning
resumes. The report compares the measured quantities with the paper's claims (docs/conventions.md
section 3); it states measurements, it does not check them against expected numbers.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError
from warp_softarm.model.presets import GRASP_R0, GRASP_S0, PAPER_TARGET

REACH_TESTS = (1, 2, 3, 4)
GRASP_TESTS = (5, 6, 7, 8)

#: Test 5/7 measures: a joint is in contact when its distance to the boundary is below this.
CONTACT_TOLERANCE = 5e-3
#: Test 5 plateau: contact joints whose curvature is within this relative band of 1/r0.
PLATEAU_BAND = 0.15
#: Test 7 spikes: local maxima of kappa above this multiple of the median of kappa on [s0, 1].
SPIKE_FACTOR = 2.0


def add_arguments(p) -> None:
    p.add_argument("--grid", type=int, default=100,
                   help="reachability map: targets per side of the grid over the reachable disc")
    p.add_argument("--workers", type=int, default=None, help="worker processes for the map (default: all cores)")
    p.add_argument("--skip-control", action="store_true", help="skip the dynamic Test 2 comparison")
    p.add_argument("--skip-map", action="store_true", help="skip the reachability map")
    p.add_argument("--force", action="store_true", help="recompute parts already finished in --out")
    p.add_argument("--quick", action="store_true",
                   help="a small smoke run (dynamic Test 2 over T = 0.1 with 2 iterations, 4x4 map): for tests, "
                        "not for the paper's numbers")


#: L-BFGS iterations of the dynamic Test 2 part: keeps `softarm paper` near a minute. The optimum
#: is not stationary then (nor after `softarm control`'s 100); the report gives the stationarity.
PAPER_CONTROL_ITERATIONS = 30


def _parts(args) -> list[tuple[str, list[str]]]:
    parts = [(f"test{k}", ["reach", "--preset", f"paper-test{k}"]) for k in REACH_TESTS]
    parts += [(f"test{k}", ["grasp", "--preset", f"paper-test{k}"]) for k in GRASP_TESTS]
    if not args.skip_control:
        cmd = ["control", "--preset", "paper-dynamic-test2"]
        if args.quick:
            cmd += ["--T", "0.1", "--max-iterations", "2"]
        else:
            cmd += ["--max-iterations", str(PAPER_CONTROL_ITERATIONS)]
        parts.append(("dynamic-test2", cmd))
    if not args.skip_map:
        cmd = ["study", "reachability-map", "--grid", str(4 if args.quick else args.grid)]
        if args.workers is not None:
            cmd += ["--workers", str(args.workers)]
        parts.append(("reachability-map", cmd))
    return parts


def run(args, timer):
    from warp_softarm.cli import main as softarm_main

    if args.grid < 2 or args.grid > 1000:
        raise InputError("--grid", args.grid, "need 2 <= grid <= 1000")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from warp_softarm.model.params import DEFAULT_DISCRETIZATION

    discretization = args.discretization or DEFAULT_DISCRETIZATION
    parts = [(name, cmd + ["--discretization", discretization]) for name, cmd in _parts(args)]
    status: dict[str, dict] = {}
    t0 = time.perf_counter()
    for i, (name, cmd) in enumerate(parts, 1):
        part_dir = out / name
        done = not args.force and _finished_with(part_dir, discretization)
        print(f"[{i}/{len(parts)}] {name}: {'reused' if done else ' '.join(cmd)}", file=sys.stderr, flush=True)
        if done:
            code = 0
        else:
            code = softarm_main(cmd + ["--out", str(part_dir)] + (["--no-figures"] if args.no_figures else []))
        status[name] = {"command": "softarm " + " ".join(cmd), "exit_code": int(code)}
        if code == 0:
            res = json.loads((part_dir / "result.json").read_text())
            timer.compute_seconds += float(res.get("compute_seconds") or 0.0)
    measured = measure_claims(out, status)
    recording = _write_recording(out, status, discretization)
    report = write_report(out, status, measured, recording, wall=time.perf_counter() - t0,
                          discretization=discretization)
    failed = [k for k, v in status.items() if v["exit_code"] != 0]
    result = {
        "discretization": discretization,
        "parts": status,
        "claims": measured,
        "report": str(report),
        "recording": recording,
        "failed_parts": failed,
    }
    if failed:
        result["failure"] = f"parts failed: {', '.join(failed)} (see their messages above)"
    return result, None


def _finished_with(part_dir: Path, discretization: str) -> bool:
    """A part finished earlier with the same discretization (another one is recomputed)."""
    try:
        return json.loads((part_dir / "result.json").read_text()).get("discretization") == discretization
    except (OSError, ValueError):
        return False


def _load(part_dir: Path):
    from warp_softarm.results import read_results

    return read_results(part_dir)


def _row(arrays: dict, key: str):
    a = arrays.get(key)
    if a is None:
        return None
    a = np.asarray(a)
    return a[0] if a.ndim >= 2 and key != "s" else a


def measure_claims(out: Path, status: dict) -> dict:
    """Measure each of the paper's claims from the parts' result files (docs/conventions.md section 3)."""
    m: dict[str, dict] = {}
    for k in REACH_TESTS:
        name = f"test{k}"
        if status.get(name, {}).get("exit_code") != 0:
            continue
        res, _ = _load(out / name)
        m[name] = {"claim": "target reachable", "reach_error": res.get("reach_error"),
                   "cost": res.get("cost"), "max_abs_kappa": res.get("max_abs_kappa"),
                   "converged": res.get("converged"), "kkt_residual": res.get("kkt_residual")}
    for k in GRASP_TESTS:
        name = f"test{k}"
        if status.get(name, {}).get("exit_code") != 0:
            continue
        res, arr = _load(out / name)
        entry = {"cost": res.get("cost"), "min_signed_distance": res.get("min_signed_distance"),
                 "max_abs_kappa": res.get("max_abs_kappa"), "converged": res.get("converged")}
        s, kappa = _row(arr, "s"), _row(arr, "kappa")
        dist = _row(arr, "signed_distance")
        if s is not None and kappa is not None:
            tail = s >= GRASP_S0 - 1e-12
            if k == 5 and dist is not None:
                contact = tail & (np.abs(dist) < CONTACT_TOLERANCE)
                kc = kappa[contact]
                entry.update(claim="kappa plateau near 1/r0 = 10 on the contact part",
                             contact_joints=int(contact.sum()),
                             median_kappa_on_contact=float(np.median(kc)) if kc.size else None,
                             fraction_within_band=float(np.mean(np.abs(kc * GRASP_R0 - 1) < PLATEAU_BAND))
                             if kc.size else None)
            if k == 6:
                entry.update(claim="max kappa slightly above 10", max_kappa=float(np.max(kappa)))
            if k == 7:
                kt = kappa[tail]
                med = float(np.median(np.abs(kt)))
                inner = kt[1:-1]
                peaks = (inner > kt[:-2]) & (inner >= kt[2:]) & (inner > SPIKE_FACTOR * med)
                entry.update(claim="three curvature spikes at three corners", spikes=int(peaks.sum()),
                             spike_s=[float(x) for x in s[tail][1:-1][peaks]], median_kappa_tail=med)
            if k == 8:
                entry.update(claim="non-trivial balance of contact and curvature energy (qualitative)")
        m[name] = entry
    if status.get("dynamic-test2", {}).get("exit_code") == 0:
        res, arr = _load(out / "dynamic-test2")
        st = res.get("static", {})
        entry = {"claim": "u^d: tip near target most of [0,T]; int J_u(u^d) < int J_u(u^s); J_v(T) slightly lower",
                 "dynamic": {k: res.get(k) for k in ("int_Jq", "int_Ju", "Jv_final", "total_J", "iterations",
                                                     "converged", "stationarity", "stop_reason")},
                 "static": {k: st.get(k) for k in ("int_Jq", "int_Ju", "Jv_final", "total_J")}}
        entry["dynamic_fraction_of_time_tip_near_target"] = res.get("tip_near_target_fraction")
        entry["static_fraction_of_time_tip_near_target"] = st.get("tip_near_target_fraction")
        entry["near_target_radius"] = (res.get("observations") or {}).get("near_target_radius")
        m["dynamic-test2"] = entry
    if status.get("reachability-map", {}).get("exit_code") == 0:
        res, _ = _load(out / "reachability-map")
        m["reachability-map"] = {k: v for k, v in res.items() if isinstance(v, (int, float, str, dict))
                                 and k not in ("parts",)}
    return m


def _write_recording(out: Path, status: dict, discretization: str):
    """One Rerun recording (out/paper.rrd) of every finished part: the eight static solutions
    (arm, uncontrolled segments, target or object, curvature, control), the static and dynamic
    Test 2 trajectories (arm per frame on the simulation-time timeline, tip trace, J_q*, J_u,
    J_v) and the reachability map's optimal cost per target and deactivation set."""
    from warp_softarm.statics.grasp import object_from_spec
    from warp_softarm.model.presets import get_preset
    from warp_softarm.recording import open_recorder

    path = out / "paper.rrd"
    try:
        with open_recorder(path, application_id="warp_softarm_paper") as rec:
            for k in REACH_TESTS + GRASP_TESTS:
                name = f"test{k}"
                if status.get(name, {}).get("exit_code") != 0:
                    continue
                _, arr = _load(out / name)
                preset = get_preset(f"paper-test{k}")
                outline = object_from_spec(preset["object"]).outline() if "object" in preset else None
                rec.log_static(name, q=arr["q"][0], kappa=arr["kappa"][0], u=arr["u"][0], s=arr["s"],
                               controlled=np.asarray(arr["controlled"]).reshape(-1, arr["q"].shape[1])[0],
                               target=None if outline is not None else preset["target"], outline=outline)
            if status.get("dynamic-test2", {}).get("exit_code") == 0:
                _, arr = _load(out / "dynamic-test2")
                controlled = get_preset("paper-dynamic-test2")
                from warp_softarm.model.presets import params_from_preset

                params = params_from_preset(controlled, discretization=discretization)
                frames = len(arr["t"])
                stride = max(1, frames // 400)
                for label in ("static", "dynamic"):
                    rec.log_trajectory(f"dynamic-test2/{label}", t=arr["t"], q=arr[f"q_{label}"][:, 0],
                                       tip=arr[f"tip_{label}"][:, 0], controlled=params.controlled, s=params.s,
                                       energies={key: arr[f"{key}_{label}"][:, 0] for key in ("J_q", "J_u", "J_v")},
                                       target=PAPER_TARGET, stride=stride)
            if status.get("reachability-map", {}).get("exit_code") == 0:
                from studies.reachability import map_columns

                arr = map_columns(out / "reachability-map")  # the map's study.zarr store
                for dset in sorted(set(arr["deactivation"].tolist())):
                    rows = arr["deactivation"] == dset
                    rec.log_map(f"reachability/{dset}", targets=arr["target"][rows], values=arr["cost"][rows],
                                reached=arr["reached"][rows])
    except (KeyError, ValueError, OSError) as exc:  # a recording must not cost the report; say why
        print(f"softarm paper: recording incomplete ({type(exc).__name__}: {exc})", file=sys.stderr)
        return str(path) if path.exists() else None
    return str(path)


def _fmt(v, spec=".4g"):
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return format(v, spec)
    return str(v)


def write_report(out: Path, status: dict, m: dict, recording, *, wall: float, discretization: str) -> Path:
    """report.md: a table of measured quantities next to the paper's claims, and the figures."""
    lines = ["# warp_softarm: the paper's tests, reproduced", "",
             f"Target q* = {PAPER_TARGET}, tau = 1e-4, N = 50 (Test 4: N = 48). Discretization: {discretization} "
             f"(docs/model.md). Wall time {wall:.1f} s.", "",
             "| test | paper's claim | measured | agrees |", "|---|---|---|---|"]
    for k in REACH_TESTS:
        e = m.get(f"test{k}")
        if e is None:
            lines.append(f"| {k} | target reachable | failed (exit {status.get(f'test{k}', {}).get('exit_code')}) | - |")
            continue
        ok = e["reach_error"] is not None and e["reach_error"] < 1e-2
        lines.append(f"| {k} | target reachable | reach error {_fmt(e['reach_error'])}, cost {_fmt(e['cost'])}, "
                     f"KKT {_fmt(e['kkt_residual'], '.1e')} | {'yes' if ok else 'no'} |")
    e = m.get("test5")
    if e:
        frac = e.get("fraction_within_band")
        ok = frac is not None and frac >= 0.5
        lines.append(f"| 5 | kappa plateau near 10 on the contact part | median kappa on contact "
                     f"{_fmt(e.get('median_kappa_on_contact'))} over {e.get('contact_joints')} joints, "
                     f"{_fmt(frac, '.0%')} within {PLATEAU_BAND:.0%} of 10 | {'yes' if ok else 'no'} |")
    e = m.get("test6")
    if e:
        mk = e.get("max_kappa")
        ok = mk is not None and 10 < mk < 13
        lines.append(f"| 6 | max kappa slightly above 10 | max kappa {_fmt(mk)} | {'yes' if ok else 'no'} |")
    e = m.get("test7")
    if e:
        ok = e.get("spikes") == 3
        lines.append(f"| 7 | three curvature spikes | {e.get('spikes')} spikes at s = "
                     f"{', '.join(f'{x:.2f}' for x in e.get('spike_s', []))} | {'yes' if ok else 'no'} |")
    e = m.get("test8")
    if e:
        lines.append(f"| 8 | balance of contact and curvature energy | cost {_fmt(e.get('cost'))}, min signed distance "
                     f"{_fmt(e.get('min_signed_distance'), '.2e')} | qualitative |")
    e = m.get("dynamic-test2")
    if e:
        d, s = e["dynamic"], e["static"]

        def less(a, b):
            return a is not None and b is not None and a < b

        lines.append(f"| dyn. 2 | int J_u(u^d) < int J_u(u^s) | {_fmt(d.get('int_Ju'), '.6g')} vs "
                     f"{_fmt(s.get('int_Ju'), '.6g')} | "
                     f"{'yes' if less(d.get('int_Ju'), s.get('int_Ju')) else 'no'} |")
        lines.append(f"| dyn. 2 | J_v(T) of u^d slightly lower | {_fmt(d.get('Jv_final'), '.3e')} vs "
                     f"{_fmt(s.get('Jv_final'), '.3e')} | "
                     f"{'yes' if less(d.get('Jv_final'), s.get('Jv_final')) else 'no'} |")
        frac_d = e.get("dynamic_fraction_of_time_tip_near_target")
        frac_s = e.get("static_fraction_of_time_tip_near_target")
        lines.append(f"| dyn. 2 | tip near target most of [0,T] | fraction of time within "
                     f"{_fmt(e.get('near_target_radius'))}: {_fmt(frac_d, '.0%')} (static {_fmt(frac_s, '.0%')}) | "
                     f"{'yes' if (frac_d or 0) > 0.5 else 'no'} |")
        lines.append(f"| dyn. 2 | J(u^d) < J(u^s) | {_fmt(d.get('total_J'))} vs {_fmt(s.get('total_J'))} | "
                     f"{'yes' if less(d.get('total_J'), s.get('total_J')) else 'no'} |")
    lines += ["", "Agreement thresholds (stated, not tuned): reached = reach error < 1e-2; plateau = at least half "
              f"of the contact joints (distance < {CONTACT_TOLERANCE}) within {PLATEAU_BAND:.0%} of 1/r0; "
              "slightly above 10 = in (10, 13); spikes = local maxima of kappa on [s0, 1] above "
              f"{SPIKE_FACTOR}x its median; tip near target = |q(1,t) - q*| below the radius shown for more than half of [0, T].",
              ""]
    if e:
        d = e["dynamic"]
        conv = d.get("converged")
        conv = conv[0] if isinstance(conv, list) else conv
        stat = d.get("stationarity")
        stat = stat[0] if isinstance(stat, list) else stat
        its = d.get("iterations")
        its = its[0] if isinstance(its, list) else its
        stop = d.get("stop_reason")
        stop = ", ".join(stop) if isinstance(stop, list) else stop
        lines += [f"The dynamic optimum after {_fmt(its)} L-BFGS iterations is "
                  f"{'converged' if conv else 'not converged'}: stationarity (projected gradient relative to "
                  f"its start) {_fmt(stat, '.2g')}, stop: {stop}. J(u^d) < J(u^s) and the "
                  "tip-near-target fraction are robust; the int J_u comparison (differences of a few tenths of a percent) "
                  "and J_v(T) depend on where the optimizer stops (docs/control.md).", ""]
    lines += ["## Parts", "", "| part | command | exit |", "|---|---|---|"]
    for name, st in status.items():
        lines.append(f"| {name} | `{st['command']}` | {st['exit_code']} |")
    lines += ["", "## Figures", ""]
    for fig in sorted(out.glob("*/*.png")):
        rel = fig.relative_to(out)
        lines.append(f"![{rel}]({rel})")
    if recording:
        lines += ["", f"Rerun recording: `{Path(recording).name}` (open with `softarm view {Path(recording).name}`)."]
    lines += ["", "Measured values in full: `result.json` (key `claims`)."]
    path = out / "report.md"
    from warp_softarm.results import atomic_write_bytes

    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path
