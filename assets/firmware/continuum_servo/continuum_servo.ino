/*
 * continuum_servo: servo board firmware for the continuum_bench robot (Arduino Mega 2560).
 *
 * Speaks the framed protocol of protocol_core.h over USB serial (115200 baud, 8N1). Every frame is
 * validated (CRC-16, length, type, values) by the shared protocol core, targets are clamped again
 * to the limits the host configured and to a maximum change per frame, and the servos go to the
 * safe pose when no valid frame has arrived for PC_WATCHDOG_MS (180 ms, inside the 200 ms bound).
 * After power-up the outputs stay off (servos limp, cables slack) until the host has completed the
 * version handshake and sent CONFIG. An AVR hardware watchdog resets the MCU if the main loop
 * hangs; after a reset all servo pins are inputs again (no pulses: limp servos).
 *
 * Servo pulses: six hardware PWM channels of the 16-bit timers 3 and 4 (50 Hz, 0.5 us
 * resolution), pins 5, 2, 3 (OC3A/B/C) and 6, 7, 8 (OC4A/B/C) for channels 0..5. The hardware
 * PWM is jitter-free and needs no interrupts. Build with -DUSE_ARDUINO_SERVO_LIB to use the
 * Arduino Servo library instead (same pins; the library is not packaged by Debian).
 *
 * Angle to pulse: 0..180.00 deg -> SERVO_MIN_US..SERVO_MAX_US (the Servo library's defaults).
 */
#include <avr/wdt.h>

#include "protocol_core.h"

#ifdef USE_ARDUINO_SERVO_LIB
#include <Servo.h>
static Servo servos[PC_N_SERVOS];
#endif

#define BAUD_RATE 115200
#define SERVO_MIN_US 544
#define SERVO_MAX_US 2400
#define STATUS_LED_PIN 13

static const uint8_t SERVO_PINS[PC_N_SERVOS] = {5, 2, 3, 6, 7, 8};

static pc_board_t board;
static uint32_t applied_version = 0xFFFFFFFFUL;

static uint16_t cdeg_to_us(uint16_t cdeg) {
  if (cdeg > PC_ABS_MAX_CDEG) cdeg = PC_ABS_MAX_CDEG;
  return (uint16_t)(SERVO_MIN_US + ((uint32_t)cdeg * (SERVO_MAX_US - SERVO_MIN_US)) / PC_ABS_MAX_CDEG);
}

#ifdef USE_ARDUINO_SERVO_LIB
static void outputs_init(void) {}
static void outputs_apply(void) {
  uint8_t i;
  for (i = 0; i < PC_N_SERVOS; i++) {
    if (board.outputs_enabled) {
      if (!servos[i].attached()) servos[i].attach(SERVO_PINS[i], SERVO_MIN_US, SERVO_MAX_US);
      servos[i].writeMicroseconds(cdeg_to_us(board.out_cdeg[i]));
    } else if (servos[i].attached()) {
      servos[i].detach();
    }
  }
}
#else
/* Timer 3 and 4: fast PWM mode 14 (TOP = ICRn), prescaler 8 -> 0.5 us per tick, 20 ms period. */
static volatile uint16_t *const OCR[PC_N_SERVOS] = {&OCR3A, &OCR3B, &OCR3C, &OCR4A, &OCR4B, &OCR4C};

static void outputs_init(void) {
  uint8_t i;
  for (i = 0; i < PC_N_SERVOS; i++) {
    digitalWrite(SERVO_PINS[i], LOW);
    pinMode(SERVO_PINS[i], OUTPUT);
  }
  TCCR3A = _BV(WGM31);
  TCCR3B = _BV(WGM33) | _BV(WGM32) | _BV(CS31);
  ICR3 = 39999;
  TCCR4A = _BV(WGM41);
  TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS41);
  ICR4 = 39999;
}

static void outputs_apply(void) {
  uint8_t i;
  for (i = 0; i < PC_N_SERVOS; i++) *OCR[i] = (uint16_t)(2u * cdeg_to_us(board.out_cdeg[i]));
  if (board.outputs_enabled) {
    TCCR3A |= _BV(COM3A1) | _BV(COM3B1) | _BV(COM3C1);
    TCCR4A |= _BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1);
  } else { /* pins back to plain LOW outputs: no pulses, servos limp */
    TCCR3A &= (uint8_t)~(_BV(COM3A1) | _BV(COM3B1) | _BV(COM3C1));
    TCCR4A &= (uint8_t)~(_BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1));
  }
}
#endif

void setup() {
  MCUSR = 0;
  wdt_disable();
  pinMode(STATUS_LED_PIN, OUTPUT);
  Serial.begin(BAUD_RATE);
  outputs_init();
  pc_board_init(&board, millis());
  outputs_apply();
  applied_version = board.outputs_version;
  wdt_enable(WDTO_250MS);
}

void loop() {
  uint8_t tx[PC_TX_CAP];
  size_t n;
  uint32_t now = millis();
  while (Serial.available() > 0) {
    pc_board_feed(&board, (uint8_t)Serial.read(), now);
  }
  pc_board_tick(&board, now);
  if (board.outputs_version != applied_version) {
    outputs_apply();
    applied_version = board.outputs_version;
  }
  n = pc_board_take_tx(&board, tx, sizeof(tx));
  if (n) Serial.write(tx, n);
  digitalWrite(STATUS_LED_PIN, board.state == PC_STATE_ACTIVE ? HIGH : LOW);
#ifdef CONTINUUM_SERVO_TEST_HANG
  /* Test build only (CONTINUUM_SERVO_TEST_FLAGS=-DCONTINUUM_SERVO_TEST_HANG build_firmware.sh):
   * once the board is ACTIVE the main loop hangs (interrupts still send the queued ACK), so the
   * simulator tests can watch the AVR watchdog reset the MCU. */
  if (board.state == PC_STATE_ACTIVE) {
    for (;;) __asm__ __volatile__("");
  }
#endif
  wdt_reset();
}
