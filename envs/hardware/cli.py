"""`continuum-bench hardware calibrate | check`: set up and verify a real rig (docs/hardware.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from continuum_bench.contracts import N_INPUTS


def _write_template(out: Path, force: bool) -> Path:
    from continuum_bench.envs.hardware.calibration import FIELD_DOCS, template

    if out.exists() and not force:
        raise SystemExit(f"{out} exists; pass --force to overwrite it")
    path = template().save(out)
    side = out.with_name(out.name + ".fields.txt")
    lines = [
        f"Fields of {out.name} (continuum_bench hardware calibration, schema v1).",
        "Every value is a template: measure it on your rig (docs/hardware.md, 'Calibration').",
        "",
    ]
    lines += [f"{k}: {v}" for k, v in FIELD_DOCS.items()]
    side.write_text("\n".join(lines) + "\n")
    return path


def _interactive(args, input_fn=input, out_fn=print) -> int:
    """Walk through the calibration on a connected (or --fake) rig; writes the result to --out."""
    from dataclasses import replace

    from continuum_bench.envs.hardware.calibration import load, template

    cal = load(args.calibration) if args.calibration else template()
    rig = None
    try:
        if args.fake:
            from continuum_bench.envs.hardware.rig import SimRig

            rig = SimRig()
            hw = rig.make_backend()
            cal = replace(rig.calibration, notes="calibrated interactively on the simulation-in-the-loop rig")
        else:
            from continuum_bench.envs.hardware.backend import HardwareBackend

            hw = HardwareBackend(cal, port=args.port)
        out_fn(
            "Step 1/3: servo zero offsets. For each cable pair, enter horn angles (deg) until the robot "
            "segment is straight with both cables just taut; press Enter to keep the current value."
        )
        servos = []
        for i, s in enumerate(cal.servos):
            zero = s.zero_offset_deg
            while True:
                ans = input_fn(f"  {s.input_name} (channel {s.channel}) zero offset [{zero:.2f}]: ").strip()
                if not ans:
                    break
                try:
                    val = float(ans)
                except ValueError:
                    out_fn(f"    not a number: {ans!r}")
                    continue
                if not s.min_deg <= val <= s.max_deg:
                    out_fn(f"    outside the limits {s.min_deg}..{s.max_deg} deg; refused")
                    continue
                zero = val
                deg = hw.calibration.u_to_deg(np.zeros(N_INPUTS))
                deg[i] = zero  # this servo at the trial angle, the others at their current zero
                for _ in range(10):  # rate-limited: several control periods to get there
                    hw.apply(np.clip(hw.calibration.deg_to_u(deg), -1.0, 1.0))
            servos.append(replace(s, zero_offset_deg=zero))
        cal = replace(cal, servos=tuple(servos))
        hw.reset(None)
        out_fn("Step 2/3: camera views. Both views are written with the current base points.")
        images = hw.capture()
        cams = []
        for c in cal.cameras:
            img = images[c.view]
            gray = img.max(axis=2)
            import cv2

            otsu, _ = cv2.threshold(gray.astype(np.uint8), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
            path = Path(args.out).with_name(f"{Path(args.out).stem}_{c.view}.png")
            cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            out_fn(f"  {c.view}: wrote {path}; Otsu threshold of this view: {otsu:.0f}")
            ans = input_fn(
                f"  {c.view} base point 'u v' in px [{c.base_point_px[0]:.1f} {c.base_point_px[1]:.1f}]: "
            ).strip()
            base = c.base_point_px if not ans else tuple(float(v) for v in ans.split())
            ans = input_fn(f"  {c.view} threshold [{int(otsu)}]: ").strip()
            thr = int(otsu) if not ans else int(ans)
            cams.append(replace(c, base_point_px=base, threshold=thr))
        cal = replace(cal, cameras=tuple(cams))
        out_fn("Step 3/3: writing the calibration.")
        hw.close()
    finally:
        if rig is not None:
            rig.close()
    path = cal.save(args.out)
    out_fn(f"wrote {path}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.interactive:
        return _interactive(args)
    path = _write_template(out, args.force)
    print(
        f"wrote template calibration {path} and the field notes {path.name}.fields.txt; edit the values "
        "(docs/hardware.md, 'Calibration'), then run `continuum-bench hardware check --calibration "
        f"{path}`"
    )
    return 0


def run_check(
    calibration: str | None,
    port: str | None,
    fake: bool,
    out_dir: Path,
    jog_u: float,
    jog_periods: int = 4,
    out_fn=print,
) -> dict:
    """Connect, handshake, jog every input by +jog_u and back, capture and encode both views."""
    import cv2

    from continuum_bench.envs.drawing import draw_views
    from continuum_bench.envs.encoder import ShapeEncoder

    if not 0 < jog_u <= 0.3:
        raise ValueError(f"--jog-u must be in (0, 0.3], got {jog_u}")
    rig = None
    result: dict = {"fake": fake, "jogs": []}
    try:
        if fake:
            from continuum_bench.envs.hardware.rig import SimRig

            rig = SimRig()
            hw = rig.make_backend()
        else:
            if calibration is None:
                raise ValueError("hardware check needs --calibration PATH (or --fake)")
            from continuum_bench.envs.hardware.backend import HardwareBackend

            hw = HardwareBackend.from_calibration(calibration, port=port)
        with hw:
            hello = hw.link.hello
            out_fn(
                f"connected to {hw.link.config.port}: protocol {hello.major}.{hello.minor}, "
                f"{hello.n_servos} servos, board watchdog {hello.watchdog_ms} ms"
            )
            result["protocol"] = f"{hello.major}.{hello.minor}"
            encoder = ShapeEncoder(hw.base_pixels())
            names = [s.input_name for s in hw.calibration.servos]
            for i, name in enumerate(names):
                u = np.zeros(N_INPUTS)
                u[i] = jog_u
                for _ in range(jog_periods):
                    hw.apply(u)
                deg = hw.limiter.last_deg[i]
                imgs = hw.capture()
                enc = encoder.encode_views(imgs)
                for _ in range(jog_periods):
                    hw.apply(np.zeros(N_INPUTS))
                out_fn(
                    f"  jog {name} (channel {hw.calibration.servos[i].channel}) to u={jog_u:+.2f} "
                    f"({deg:.1f} deg) and back: ok; encodings "
                    f"{', '.join(v + ('=ok' if e.ok else '=' + e.reason) for v, e in enc.items())}"
                )
                result["jogs"].append(
                    {"input": name, "deg": float(deg), "encoded": {v: bool(e.ok) for v, e in enc.items()}}
                )
            images = hw.capture()
            encodings = encoder.encode_views(images)
            cps = {v: e.control_points for v, e in encodings.items() if e.ok}
            panel = draw_views(images, cps, None, hw.views, scale=2)
            out_dir.mkdir(parents=True, exist_ok=True)
            png = out_dir / "check_views.png"
            cv2.imwrite(str(png), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
            result["views_png"] = str(png)
            result["encoded"] = {v: {"ok": bool(e.ok), "reason": e.reason} for v, e in encodings.items()}
            for v, e in encodings.items():
                out_fn(f"  {v}: " + ("curve encoded" if e.ok else f"NOT encoded: {e.reason}"))
            tip = hw.tip_position_m()
            result["tip_m"] = None if tip is None else [float(x) for x in tip]
            out_fn(
                "  tip: "
                + (
                    f"{np.round(tip, 4).tolist()} m"
                    if tip is not None
                    else f"none ({hw.tip_unavailable_reason or 'tracker sent nothing recent'})"
                )
            )
            st = hw.link.status()
            result["board"] = {
                "state": st.state.name,
                "rx_ok": st.rx_ok,
                "rx_rejected": st.rx_rejected,
                "watchdog_trips": st.watchdog_trips,
                "actuations": st.actuations,
            }
            result["cameras"] = hw.cameras.report()
            out_fn(f"  board: {st.rx_ok} frames ok, {st.rx_rejected} rejected, {st.watchdog_trips} watchdog trips")
            out_fn(f"wrote {png} (both views with the encoded curves)")
        result["safe_pose_on_close"] = True
    finally:
        if rig is not None:
            rig.close()
    (out_dir / "check.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result


def cmd_check(args: argparse.Namespace) -> int:
    """Exit status 0: every view encoded; 1: the check ran and a view failed; 2: it could not run
    (bad or missing calibration, no link, no camera), with the reason on one line."""
    try:
        res = run_check(args.calibration, args.port, args.fake, Path(args.out), args.jog_u)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"hardware check failed: {exc}", file=sys.stderr)
        return 2
    return 0 if all(e["ok"] for e in res["encoded"].values()) else 1


def add_hardware_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "hardware",
        help="set up and check a real robot (servo board, cameras, tip tracker)",
        description="Tools for the real rig (docs/hardware.md). `calibrate` writes a calibration file; "
        "`check` connects to the servo board, jogs every input a little and saves both camera views "
        "with the encoded curves.",
    )
    hsub = p.add_subparsers(dest="hw_command", required=True, metavar="SUBCOMMAND")
    c = hsub.add_parser(
        "calibrate",
        help="write a calibration template (default) or calibrate step by step (--interactive)",
        description="Without --interactive: write a template calibration JSON (servo channel per cable "
        "pair, zero offsets, cable mm per degree, limits, camera device ids, per-view base point and "
        "threshold, tip tracker) plus OUT.fields.txt explaining every field; nothing is moved. With "
        "--interactive: connect to the board, jog each servo to the zero offsets you type, capture both "
        "views (written next to OUT as PNG, with an Otsu threshold suggestion) and ask for base points "
        "and thresholds; the result is written to OUT.",
    )
    c.add_argument("--out", default="hardware_calibration.json", help="calibration file to write")
    c.add_argument("--force", action="store_true", help="overwrite an existing file")
    c.add_argument("--interactive", action="store_true", help="walk through the steps on a connected rig")
    c.add_argument("--calibration", default=None, help="--interactive: start from this file instead of the template")
    c.add_argument("--port", default=None, help="serial port (default: the calibration's serial_port)")
    c.add_argument("--fake", action="store_true", help="--interactive against the simulation-in-the-loop rig")
    c.set_defaults(func=cmd_calibrate)
    k = hsub.add_parser(
        "check",
        help="connect, handshake, jog each input, save both views with encoded curves",
        description="Open the servo board's port, do the version handshake and send the calibrated limits, "
        "jog each of the six inputs by +JOG_U for a few control periods and back, capture both cameras, "
        "encode them and write OUT/check_views.png (views with the fitted curves) and OUT/check.json. "
        "Leaves the robot in its safe pose. --fake runs against the pty fake servo board and fake cameras "
        "of the simulation-in-the-loop rig (no hardware needed). Exit status 1 if a view cannot be encoded.",
    )
    k.add_argument("--calibration", default=None, help="calibration JSON (from `hardware calibrate`)")
    k.add_argument("--port", default=None, help="serial port (default: the calibration's serial_port)")
    k.add_argument("--fake", action="store_true", help="use the fake board and fake cameras (sim in the loop)")
    k.add_argument("--jog-u", type=float, default=0.15, help="jog size in normalized command units (default 0.15)")
    k.add_argument("--out", default="results/hardware_check", help="output folder (default results/hardware_check)")
    k.set_defaults(func=cmd_check)
    return p
