"""`continuum-bench hardware` commands and the firmware build."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from continuum_bench.harness.cli import build_parser, main

FIRMWARE = Path(__file__).resolve().parents[1] / "assets" / "firmware"


@pytest.mark.parametrize(
    "argv", [["hardware", "--help"], ["hardware", "calibrate", "--help"], ["hardware", "check", "--help"]]
)
def test_help_explains_subcommands(argv, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert {"hardware": "calibrate", "calibrate": "template", "check": "jog"}[argv[-2]] in out


def test_calibrate_writes_loadable_template(tmp_path, capsys):
    from continuum_bench.envs.hardware.calibration import load

    out = tmp_path / "rig.json"
    assert main(["hardware", "calibrate", "--out", str(out)]) == 0
    cal = load(out)
    assert len(cal.servos) == 6 and (tmp_path / "rig.json.fields.txt").read_text().count("servos[]") >= 5
    with pytest.raises(SystemExit, match="exists"):
        main(["hardware", "calibrate", "--out", str(out)])


def test_check_fake_jogs_and_writes_views(tmp_path, capsys):
    assert main(["hardware", "check", "--fake", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "check.json").read_text())
    assert len(res["jogs"]) == 6 and all(all(j["encoded"].values()) for j in res["jogs"])
    assert res["board"]["rx_rejected"] == 0 and res["board"]["watchdog_trips"] == 0
    assert (tmp_path / "check_views.png").stat().st_size > 1000
    assert "protocol 1.0" in capsys.readouterr().out


def test_check_without_calibration_is_a_clear_error(tmp_path, capsys):
    assert main(["hardware", "check", "--out", str(tmp_path)]) == 2
    assert "needs --calibration" in capsys.readouterr().err


def test_firmware_builds_with_debian_toolchain(tmp_path):
    missing = [t for t in ("arduino-builder", "avr-gcc", "arduino-ctags") if shutil.which(t) is None]
    if not Path("/usr/share/arduino/hardware/arduino/avr").is_dir():
        missing.append("arduino-core-avr")
    if missing:
        if os.environ.get("CONTINUUM_BENCH_REQUIRE_FIRMWARE") == "1":
            pytest.fail(f"CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 but the Arduino toolchain is missing: {missing}")
        pytest.skip(
            f"Arduino toolchain not installed ({', '.join(missing)}); apt-get install arduino-core-avr "
            "gcc-avr avr-libc arduino-builder arduino-ctags (CI sets CONTINUUM_BENCH_REQUIRE_FIRMWARE=1)"
        )
    res = subprocess.run(
        ["bash", str(FIRMWARE / "build_firmware.sh"), str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    own = [
        ln
        for ln in (res.stdout + res.stderr).splitlines()
        if ("protocol_core" in ln or "continuum_servo.ino" in ln) and "warning" in ln
    ]
    assert not own, "warnings in the sketch or the protocol core:\n" + "\n".join(own)
    hexfile = tmp_path / "continuum_servo.ino.hex"
    assert hexfile.stat().st_size > 1000
    size = subprocess.run(
        ["avr-size", str(tmp_path / "continuum_servo.ino.elf")], capture_output=True, text=True
    ).stdout
    text, data, bss = (int(x) for x in size.splitlines()[1].split()[:3])
    print(f"firmware: flash {text + data} B of 253952, RAM {data + bss} B of 8192")
    assert text + data < 253952 and data + bss < 8192 - 2048  # leave room for the stack


def test_calibrate_interactive_on_fake_rig(tmp_path):
    import argparse

    from continuum_bench.envs.hardware.calibration import load
    from continuum_bench.envs.hardware.cli import _interactive

    answers = iter(["abc", "200", "92.5", "", "", "", "", "", "", "127.5 67.7", "", "", "110"])
    out = tmp_path / "cal.json"
    args = argparse.Namespace(calibration=None, fake=True, port=None, out=str(out))
    printed = []
    assert _interactive(args, input_fn=lambda prompt: next(answers), out_fn=printed.append) == 0
    cal = load(out)
    assert cal.servos[0].zero_offset_deg == 92.5 and cal.servos[1].zero_offset_deg == 90.0
    assert cal.camera("view2").threshold == 110 and cal.camera("view1").base_point_px == (127.5, 67.7)
    assert any("not a number" in p for p in printed) and any("refused" in p for p in printed)
    assert (tmp_path / "cal_view1.png").exists()
