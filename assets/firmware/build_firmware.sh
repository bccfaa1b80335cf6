#!/usr/bin/env bash
# Build the servo-board sketch for the Arduino Mega 2560 with Debian's Arduino toolchain
# (apt-get install arduino-core-avr gcc-avr avr-libc arduino-builder arduino-ctags).
# Usage: build_firmware.sh [BUILD_DIR]   (default: a temporary folder; prints the .hex path)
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
  -prefs "compiler.cpp.extra_flags=-DDECIMAL_DIG=__DECIMAL_DIG__" \
  "$HERE/continuum_servo/continuum_servo.ino"
echo "firmware: $BUILD/continuum_servo.ino.hex"
