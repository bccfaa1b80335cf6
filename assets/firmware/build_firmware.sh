#!/usr/bin/env bash
# Build the servo-board sketch for the Arduino Mega 2560 with Debian's Arduino toolchain
# (apt-get install arduino-core-avr gcc-avr avr-libc arduino-builder arduino-ctags).
# Usage: build_firmware.sh [BUILD_DIR]   (default: a temporary folder; prints the .hex path)
# BUILD_DIR keeps continuum_servo.ino.hex (to flash) and continuum_servo.ino.elf (the same program
# with symbols: avr-size, and the simulator tests in tests/test_firmware_simavr.py).
# CONTINUUM_SERVO_TEST_FLAGS (default empty): extra compiler flags for test builds only, e.g.
# -DCONTINUUM_SERVO_TEST_HANG (see continuum_servo.ino); never set it for a board you flash.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
BUILD="${1:-$(mktemp -d)}"
mkdir -p "$BUILD" "$BUILD/.tools"
HW_CORE="${ARDUINO_HARDWARE:-/usr/share/arduino/hardware}"
HW_BUILDER="${ARDUINO_BUILDER_PLATFORM:-/usr/share/arduino-builder}"  # ctags recipe lives here on Debian
for tool in arduino-builder avr-gcc arduino-ctags; do
  command -v "$tool" >/dev/null || { echo "missing $tool: apt-get install arduino-core-avr gcc-avr avr-libc arduino-builder arduino-ctags" >&2; exit 3; }
done
[ -d "$HW_CORE/arduino/avr" ] || { echo "missing $HW_CORE/arduino/avr: apt-get install arduino-core-avr" >&2; exit 3; }
# DECIMAL_DIG: Debian bookworm's arduino-core-avr 1.8.7 uses it in WString.cpp, but gcc-avr 5.4's
# float.h defines it for C99 only, not C++11; define it to the compiler's own value.
arduino-builder -compile -hardware "$HW_BUILDER" -hardware "$HW_CORE" -tools "$BUILD/.tools" \
  -fqbn arduino:avr:mega:cpu=atmega2560 -build-path "$BUILD" -warnings all \
  -prefs "compiler.cpp.extra_flags=-DDECIMAL_DIG=__DECIMAL_DIG__ ${CONTINUUM_SERVO_TEST_FLAGS:-}" \
  "$HERE/continuum_servo/continuum_servo.ino"
[ -z "${CONTINUUM_SERVO_TEST_FLAGS:-}" ] || echo "TEST BUILD (${CONTINUUM_SERVO_TEST_FLAGS}): do not flash this firmware"
echo "firmware: $BUILD/continuum_servo.ino.hex"
echo "elf: $BUILD/continuum_servo.ino.elf"
