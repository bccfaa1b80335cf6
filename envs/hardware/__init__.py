"""The hardware backend: the same env on a real cable-driven robot (docs/hardware.md).

`make_hardware_backend(calibration=PATH)` is what `TendonRobotEnv(backend="hardware", ...)` calls.
Submodules: protocol (frames, CRC, limits), link (serial), calibration, cameras, tip, backend
(HardwareBackend), fake (pty servo board, fake cameras), rig (simulation in the loop), cli.
"""

from __future__ import annotations


def make_hardware_backend(calibration=None, port: str | None = None, rig=None, **kwargs):
    """Build a HardwareBackend from a calibration (path or Calibration), or from a SimRig."""
    from continuum_bench.envs.hardware.backend import HardwareBackend
    from continuum_bench.envs.hardware.calibration import Calibration, load

    if rig is not None:
        if calibration is not None or port is not None:
            raise ValueError("pass either rig= or calibration=/port=, not both")
        return rig.make_backend(**kwargs)
    if calibration is None:
        raise ValueError(
            "backend='hardware' needs calibration=PATH (write a template with "
            "`continuum-bench hardware calibrate --out rig.json`)"
        )
    cal = calibration if isinstance(calibration, Calibration) else load(calibration)
    return HardwareBackend(cal, port=port, **kwargs)
