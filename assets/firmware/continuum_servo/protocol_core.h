/*
 * continuum_servo protocol core: framing, CRC-16, validation, clamping and the 200 ms link
 * watchdog of the servo board. Plain C99 with no Arduino dependency, so the same file builds into
 * the Arduino Mega sketch and into a host shared library that the Python tests drive (ctypes).
 *
 * Frame (all multi-byte fields little-endian):
 *   0xA5 | len (payload bytes, 0..PC_MAX_PAYLOAD) | seq | type | payload[len] | crc16 lo | crc16 hi
 *   crc16 = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout) over
 *           len, seq, type and payload.
 * The board answers every valid request with a reply carrying the request's seq. Frames that fail
 * framing (CRC, oversize length, inter-byte timeout) are dropped silently and counted; frames that
 * pass framing but fail validation are answered with NACK and counted as rejected too.
 * See docs/hardware.md for the message table.
 */
#ifndef CONTINUUM_PROTOCOL_CORE_H
#define CONTINUUM_PROTOCOL_CORE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define PC_START_BYTE 0xA5
#define PC_VERSION_MAJOR 1
#define PC_VERSION_MINOR 0
#define PC_MAX_PAYLOAD 40
#define PC_OVERHEAD 6 /* start, len, seq, type, crc lo, crc hi */
#define PC_MAX_FRAME (PC_MAX_PAYLOAD + PC_OVERHEAD)
#define PC_N_SERVOS 6
/* No valid frame for this long while ACTIVE: command the safe pose. 180 ms leaves 20 ms of the
 * 200 ms guarantee for the main loop and the servo pulse period. */
#define PC_WATCHDOG_MS 180
#define PC_INTERBYTE_TIMEOUT_MS 20 /* a frame with a gap longer than this is dropped (truncated) */
#define PC_ABS_MAX_CDEG 18000      /* 180.00 degrees: the absolute servo range */
#define PC_TX_CAP 128

/* message types: requests (host -> board) */
#define PC_MSG_HELLO 0x01       /* [major, minor] -> HELLO_REPLY */
#define PC_MSG_CONFIG 0x02      /* 6 x [min u16, max u16, safe u16] cdeg, max_step u16 cdeg -> ACK */
#define PC_MSG_SET_TARGETS 0x03 /* 6 x u16 cdeg, in board channel order -> ACK */
#define PC_MSG_HEARTBEAT 0x04   /* [] -> ACK; keeps the watchdog fed, changes nothing */
#define PC_MSG_SAFE 0x05        /* [] -> ACK; safe pose now, clears the watchdog latch */
#define PC_MSG_GET_STATUS 0x06  /* [] -> STATUS */
/* replies (board -> host) */
#define PC_MSG_HELLO_REPLY 0x81 /* [major, minor, n_servos, watchdog_ms u16] */
#define PC_MSG_ACK 0x82         /* [acked type, flags, state] */
#define PC_MSG_NACK 0x83        /* [reason, state] */
#define PC_MSG_STATUS 0x84      /* [state, rx_ok u32, rx_rejected u32, noise u32, actuations u32, trips u16] */

#define PC_CONFIG_LEN (PC_N_SERVOS * 6 + 2)
#define PC_TARGETS_LEN (PC_N_SERVOS * 2)
#define PC_STATUS_LEN 19

/* ACK flags */
#define PC_FLAG_RANGE_CLAMPED 0x01 /* a target was outside the configured limits */
#define PC_FLAG_STEP_LIMITED 0x02  /* a target moved more than max_step from the current output */

/* NACK reasons */
#define PC_NACK_UNKNOWN_TYPE 1
#define PC_NACK_BAD_LENGTH 2
#define PC_NACK_BAD_VALUE 3
#define PC_NACK_NOT_CONFIGURED 4
#define PC_NACK_TRIPPED 5
#define PC_NACK_VERSION 6

/* board states */
#define PC_STATE_UNCONFIGURED 0 /* after power-up: outputs off (servos limp) until CONFIG */
#define PC_STATE_SAFE 1         /* holding the configured safe pose */
#define PC_STATE_ACTIVE 2       /* following SET_TARGETS */

/* framing rejection reasons (counted, never answered) */
#define PC_REJECT_CRC 1
#define PC_REJECT_OVERSIZE 2
#define PC_REJECT_TRUNCATED 3

typedef struct {
  /* parser */
  uint8_t pstate;
  uint8_t buf[PC_MAX_FRAME];
  uint8_t n;
  uint32_t last_byte_ms;
  /* configuration */
  uint8_t handshake_ok;
  uint16_t min_cdeg[PC_N_SERVOS], max_cdeg[PC_N_SERVOS], safe_cdeg[PC_N_SERVOS];
  uint16_t max_step_cdeg;
  /* outputs */
  uint8_t state;
  uint8_t tripped; /* latched by the watchdog; cleared by SAFE or CONFIG */
  uint8_t outputs_enabled;
  uint16_t out_cdeg[PC_N_SERVOS];
  uint32_t outputs_version; /* incremented whenever out_cdeg or outputs_enabled changes */
  uint32_t last_valid_ms;
  /* counters */
  uint32_t rx_ok, rx_rejected, noise_bytes, actuations;
  uint16_t watchdog_trips;
  uint8_t last_reject;
  /* replies waiting to be sent */
  uint8_t tx[PC_TX_CAP];
  uint16_t tx_len;
} pc_board_t;

uint16_t pc_crc16(const uint8_t *data, size_t n);
/* Writes one frame into out (capacity cap); returns its length, or 0 if it does not fit. */
size_t pc_encode(uint8_t *out, size_t cap, uint8_t seq, uint8_t type, const uint8_t *payload, uint8_t len);

void pc_board_init(pc_board_t *b, uint32_t now_ms);
/* One received byte at time now_ms (ms, any origin, wraps). */
void pc_board_feed(pc_board_t *b, uint8_t byte, uint32_t now_ms);
/* Call often (every loop): inter-byte timeout and the link watchdog. */
void pc_board_tick(pc_board_t *b, uint32_t now_ms);
/* Moves pending reply bytes into out; returns how many. */
size_t pc_board_take_tx(pc_board_t *b, uint8_t *out, size_t cap);

/* accessors for the host harness (ctypes) */
size_t pc_board_size(void);
uint8_t pc_board_state(const pc_board_t *b);
uint16_t pc_board_output(const pc_board_t *b, uint8_t channel);
uint8_t pc_board_outputs_enabled(const pc_board_t *b);
uint32_t pc_board_counter(const pc_board_t *b, uint8_t which); /* 0 ok, 1 rejected, 2 noise, 3 actuations, 4 trips */

#ifdef __cplusplus
}
#endif

#endif
