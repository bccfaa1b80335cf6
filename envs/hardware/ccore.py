"""The firmware's protocol core (protocol_core.c) compiled for the host and driven via ctypes.

The same C file is compiled into the Arduino sketch; running it here lets the tests check the
firmware's framing, clamping and watchdog without a board (with an injected millisecond clock).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np

from continuum_bench.contracts import N_INPUTS


def firmware_dir() -> Path:
    from continuum_bench.assets.params import ASSET_DIR

    return Path(ASSET_DIR) / "firmware" / "continuum_servo"


def build_core(out_dir: str | Path, cc: str | None = None) -> Path:
    """Compile protocol_core.c into a shared library with strict warnings; returns its path."""
    cc = cc or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise FileNotFoundError("no C compiler (gcc/cc) found; Debian: apt-get install gcc")
    src = firmware_dir() / "protocol_core.c"
    out = Path(out_dir) / "libprotocol_core.so"
    cmd = [
        cc,
        "-std=c99",
        "-O2",
        "-Wall",
        "-Wextra",
        "-Werror",
        "-pedantic",
        "-shared",
        "-fPIC",
        str(src),
        "-o",
        str(out),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"compiling {src} failed:\n{' '.join(cmd)}\n{res.stderr}")
    return out


class CCore:
    """One `pc_board_t` of the C core; mirrors fake.BoardCore's interface."""

    def __init__(self, lib_path: str | Path, now_ms: int = 0):
        lib = ctypes.CDLL(str(lib_path))
        vp, u8, u16, u32, sz = ctypes.c_void_p, ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_size_t
        lib.pc_board_size.restype = sz
        lib.pc_board_init.argtypes = [vp, u32]
        lib.pc_board_feed.argtypes = [vp, u8, u32]
        lib.pc_board_tick.argtypes = [vp, u32]
        lib.pc_board_take_tx.argtypes = [vp, ctypes.c_char_p, sz]
        lib.pc_board_take_tx.restype = sz
        lib.pc_board_state.argtypes = [vp]
        lib.pc_board_state.restype = u8
        lib.pc_board_output.argtypes = [vp, u8]
        lib.pc_board_output.restype = u16
        lib.pc_board_outputs_enabled.argtypes = [vp]
        lib.pc_board_outputs_enabled.restype = u8
        lib.pc_board_counter.argtypes = [vp, u8]
        lib.pc_board_counter.restype = u32
        lib.pc_crc16.argtypes = [ctypes.c_char_p, sz]
        lib.pc_crc16.restype = u16
        lib.pc_encode.argtypes = [ctypes.c_char_p, sz, u8, u8, ctypes.c_char_p, u8]
        lib.pc_encode.restype = sz
        self.lib = lib
        self._mem = ctypes.create_string_buffer(lib.pc_board_size())
        self._b = ctypes.cast(self._mem, vp)
        lib.pc_board_init(self._b, now_ms & 0xFFFFFFFF)

    def feed(self, data: bytes, now_ms: int) -> None:
        feed, b, t = self.lib.pc_board_feed, self._b, now_ms & 0xFFFFFFFF
        for byte in data:
            feed(b, byte, t)

    def tick(self, now_ms: int) -> None:
        self.lib.pc_board_tick(self._b, now_ms & 0xFFFFFFFF)

    def take_tx(self) -> bytes:
        buf = ctypes.create_string_buffer(256)
        n = self.lib.pc_board_take_tx(self._b, buf, 256)
        return buf.raw[:n]

    @property
    def state(self) -> int:
        return self.lib.pc_board_state(self._b)

    @property
    def out_cdeg(self) -> np.ndarray:
        return np.array([self.lib.pc_board_output(self._b, i) for i in range(N_INPUTS)], dtype=np.int64)

    @property
    def outputs_enabled(self) -> bool:
        return bool(self.lib.pc_board_outputs_enabled(self._b))

    def _counter(self, k: int) -> int:
        return int(self.lib.pc_board_counter(self._b, k))

    rx_ok = property(lambda self: self._counter(0))
    rx_rejected = property(lambda self: self._counter(1))
    noise_bytes = property(lambda self: self._counter(2))
    actuations = property(lambda self: self._counter(3))
    watchdog_trips = property(lambda self: self._counter(4))

    def crc16(self, data: bytes) -> int:
        return int(self.lib.pc_crc16(data, len(data)))

    def encode(self, seq: int, msg_type: int, payload: bytes) -> bytes:
        buf = ctypes.create_string_buffer(64)
        n = self.lib.pc_encode(buf, 64, seq, msg_type, payload, len(payload))
        return buf.raw[:n]
