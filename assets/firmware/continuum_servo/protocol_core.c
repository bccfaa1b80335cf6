/* continuum_servo protocol core; see protocol_core.h. Mirrored byte-for-byte by
 * continuum_bench.envs.hardware.fake.BoardCore (the tests hold the two together). */
#include "protocol_core.h"

#include <string.h>

enum { P_HUNT = 0, P_LEN, P_SEQ, P_TYPE, P_PAYLOAD, P_CRC_LO, P_CRC_HI };

uint16_t pc_crc16(const uint8_t *data, size_t n) {
  uint16_t crc = 0xFFFF;
  size_t i;
  uint8_t k;
  for (i = 0; i < n; i++) {
    crc ^= (uint16_t)((uint16_t)data[i] << 8);
    for (k = 0; k < 8; k++) {
      crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
  }
  return crc;
}

size_t pc_encode(uint8_t *out, size_t cap, uint8_t seq, uint8_t type, const uint8_t *payload, uint8_t len) {
  size_t total = (size_t)len + PC_OVERHEAD;
  uint16_t crc;
  if (len > PC_MAX_PAYLOAD || total > cap) return 0;
  out[0] = PC_START_BYTE;
  out[1] = len;
  out[2] = seq;
  out[3] = type;
  if (len) memcpy(out + 4, payload, len);
  crc = pc_crc16(out + 1, (size_t)len + 3);
  out[4 + len] = (uint8_t)(crc & 0xFF);
  out[5 + len] = (uint8_t)(crc >> 8);
  return total;
}

static uint16_t rd16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static void wr16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)(v & 0xFF); p[1] = (uint8_t)(v >> 8); }
static void wr32(uint8_t *p, uint32_t v) {
  p[0] = (uint8_t)(v & 0xFF); p[1] = (uint8_t)((v >> 8) & 0xFF);
  p[2] = (uint8_t)((v >> 16) & 0xFF); p[3] = (uint8_t)(v >> 24);
}

static void reply(pc_board_t *b, uint8_t seq, uint8_t type, const uint8_t *payload, uint8_t len) {
  size_t n = pc_encode(b->tx + b->tx_len, (size_t)(PC_TX_CAP - b->tx_len), seq, type, payload, len);
  b->tx_len = (uint16_t)(b->tx_len + n); /* a reply that does not fit is dropped */
}

static void nack(pc_board_t *b, uint8_t seq, uint8_t reason) {
  uint8_t p[2];
  p[0] = reason;
  p[1] = b->state;
  b->rx_rejected++;
  b->last_reject = (uint8_t)(0x10 + reason);
  reply(b, seq, PC_MSG_NACK, p, 2);
}

static void ack(pc_board_t *b, uint8_t seq, uint8_t type, uint8_t flags) {
  uint8_t p[3];
  p[0] = type;
  p[1] = flags;
  p[2] = b->state;
  reply(b, seq, PC_MSG_ACK, p, 3);
}

static void go_safe(pc_board_t *b) {
  uint8_t i;
  for (i = 0; i < PC_N_SERVOS; i++) b->out_cdeg[i] = b->safe_cdeg[i];
  b->outputs_enabled = 1;
  b->state = PC_STATE_SAFE;
  b->outputs_version++;
}

static void reject(pc_board_t *b, uint8_t reason) {
  b->rx_rejected++;
  b->last_reject = reason;
  b->pstate = P_HUNT;
  b->n = 0;
}

void pc_board_init(pc_board_t *b, uint32_t now_ms) {
  uint8_t i;
  memset(b, 0, sizeof(*b));
  for (i = 0; i < PC_N_SERVOS; i++) {
    b->min_cdeg[i] = 9000;
    b->max_cdeg[i] = 9000;
    b->safe_cdeg[i] = 9000;
    b->out_cdeg[i] = 9000;
  }
  b->max_step_cdeg = 0;
  b->state = PC_STATE_UNCONFIGURED;
  b->last_byte_ms = now_ms;
  b->last_valid_ms = now_ms;
}

static void handle(pc_board_t *b) {
  uint8_t len = b->buf[1], seq = b->buf[2], type = b->buf[3];
  const uint8_t *p = b->buf + 4;
  uint8_t i, flags = 0;
  uint8_t out[PC_STATUS_LEN];
  switch (type) {
    case PC_MSG_HELLO:
      if (len != 2) { nack(b, seq, PC_NACK_BAD_LENGTH); return; }
      b->handshake_ok = (uint8_t)(p[0] == PC_VERSION_MAJOR);
      out[0] = PC_VERSION_MAJOR;
      out[1] = PC_VERSION_MINOR;
      out[2] = PC_N_SERVOS;
      wr16(out + 3, PC_WATCHDOG_MS);
      b->rx_ok++;
      reply(b, seq, PC_MSG_HELLO_REPLY, out, 5);
      break;
    case PC_MSG_CONFIG: {
      uint16_t step;
      if (len != PC_CONFIG_LEN) { nack(b, seq, PC_NACK_BAD_LENGTH); return; }
      if (!b->handshake_ok) { nack(b, seq, PC_NACK_VERSION); return; }
      for (i = 0; i < PC_N_SERVOS; i++) {
        uint16_t lo = rd16(p + 6 * i), hi = rd16(p + 6 * i + 2), safe = rd16(p + 6 * i + 4);
        if (!(lo <= safe && safe <= hi && hi <= PC_ABS_MAX_CDEG)) { nack(b, seq, PC_NACK_BAD_VALUE); return; }
      }
      step = rd16(p + 6 * PC_N_SERVOS);
      if (step == 0 || step > PC_ABS_MAX_CDEG) { nack(b, seq, PC_NACK_BAD_VALUE); return; }
      for (i = 0; i < PC_N_SERVOS; i++) {
        b->min_cdeg[i] = rd16(p + 6 * i);
        b->max_cdeg[i] = rd16(p + 6 * i + 2);
        b->safe_cdeg[i] = rd16(p + 6 * i + 4);
      }
      b->max_step_cdeg = step;
      b->tripped = 0;
      go_safe(b);
      b->rx_ok++;
      ack(b, seq, type, 0);
      break;
    }
    case PC_MSG_SET_TARGETS:
      if (len != PC_TARGETS_LEN) { nack(b, seq, PC_NACK_BAD_LENGTH); return; }
      if (b->state == PC_STATE_UNCONFIGURED) { nack(b, seq, PC_NACK_NOT_CONFIGURED); return; }
      if (b->tripped) { nack(b, seq, PC_NACK_TRIPPED); return; }
      for (i = 0; i < PC_N_SERVOS; i++) {
        int32_t t = (int32_t)rd16(p + 2 * i), cur = (int32_t)b->out_cdeg[i], step = (int32_t)b->max_step_cdeg;
        if (t < (int32_t)b->min_cdeg[i]) { t = b->min_cdeg[i]; flags |= PC_FLAG_RANGE_CLAMPED; }
        if (t > (int32_t)b->max_cdeg[i]) { t = b->max_cdeg[i]; flags |= PC_FLAG_RANGE_CLAMPED; }
        if (t - cur > step) { t = cur + step; flags |= PC_FLAG_STEP_LIMITED; }
        if (cur - t > step) { t = cur - step; flags |= PC_FLAG_STEP_LIMITED; }
        b->out_cdeg[i] = (uint16_t)t;
      }
      b->state = PC_STATE_ACTIVE;
      b->outputs_enabled = 1;
      b->outputs_version++;
      b->actuations++;
      b->rx_ok++;
      ack(b, seq, type, flags);
      break;
    case PC_MSG_HEARTBEAT:
      if (len != 0) { nack(b, seq, PC_NACK_BAD_LENGTH); return; }
      b->rx_ok++;
      ack(b, seq, type, 0);
      break;
    case PC_MSG_SAFE:
      if (len != 0) { nack(b, seq, PC_NACK_BAD_LENGTH); return; }
      if (b->state != PC_STATE_UNCONFIGURED) go_safe(b);
      b->tripped = 0;
      b->rx_ok++;
      ack(b, seq, type, 0);
      break;
    case PC_MSG_GET_STATUS:
      if (len != 0) { nack(b, seq, PC_NACK_BAD_LENGTH); return; }
      b->rx_ok++;
      out[0] = b->state;
      wr32(out + 1, b->rx_ok);
      wr32(out + 5, b->rx_rejected);
      wr32(out + 9, b->noise_bytes);
      wr32(out + 13, b->actuations);
      wr16(out + 17, b->watchdog_trips);
      reply(b, seq, PC_MSG_STATUS, out, PC_STATUS_LEN);
      break;
    default:
      nack(b, seq, PC_NACK_UNKNOWN_TYPE);
      return;
  }
  b->last_valid_ms = b->last_byte_ms;
}

void pc_board_feed(pc_board_t *b, uint8_t byte, uint32_t now_ms) {
  if (b->pstate != P_HUNT && (uint32_t)(now_ms - b->last_byte_ms) > PC_INTERBYTE_TIMEOUT_MS) {
    reject(b, PC_REJECT_TRUNCATED);
  }
  b->last_byte_ms = now_ms;
  switch (b->pstate) {
    case P_HUNT:
      if (byte == PC_START_BYTE) {
        b->buf[0] = byte;
        b->n = 1;
        b->pstate = P_LEN;
      } else {
        b->noise_bytes++;
      }
      break;
    case P_LEN:
      if (byte > PC_MAX_PAYLOAD) {
        reject(b, PC_REJECT_OVERSIZE);
        if (byte == PC_START_BYTE) { /* resynchronise on a repeated start byte */
          b->buf[0] = byte;
          b->n = 1;
          b->pstate = P_LEN;
        }
      } else {
        b->buf[b->n++] = byte;
        b->pstate = P_SEQ;
      }
      break;
    case P_SEQ:
      b->buf[b->n++] = byte;
      b->pstate = P_TYPE;
      break;
    case P_TYPE:
      b->buf[b->n++] = byte;
      b->pstate = b->buf[1] ? P_PAYLOAD : P_CRC_LO;
      break;
    case P_PAYLOAD:
      b->buf[b->n++] = byte;
      if (b->n == 4 + b->buf[1]) b->pstate = P_CRC_LO;
      break;
    case P_CRC_LO:
      b->buf[b->n++] = byte;
      b->pstate = P_CRC_HI;
      break;
    default: { /* P_CRC_HI */
      uint8_t len = b->buf[1];
      uint16_t crc;
      b->buf[b->n++] = byte;
      crc = pc_crc16(b->buf + 1, (size_t)len + 3);
      if (crc != rd16(b->buf + 4 + len)) {
        reject(b, PC_REJECT_CRC);
        return;
      }
      b->pstate = P_HUNT;
      b->n = 0;
      handle(b);
      break;
    }
  }
}

void pc_board_tick(pc_board_t *b, uint32_t now_ms) {
  if (b->pstate != P_HUNT && (uint32_t)(now_ms - b->last_byte_ms) > PC_INTERBYTE_TIMEOUT_MS) {
    reject(b, PC_REJECT_TRUNCATED);
  }
  if (b->state == PC_STATE_ACTIVE && (uint32_t)(now_ms - b->last_valid_ms) >= PC_WATCHDOG_MS) {
    go_safe(b);
    b->tripped = 1;
    b->watchdog_trips++;
  }
}

size_t pc_board_take_tx(pc_board_t *b, uint8_t *out, size_t cap) {
  size_t n = b->tx_len < cap ? b->tx_len : cap;
  memcpy(out, b->tx, n);
  memmove(b->tx, b->tx + n, b->tx_len - n);
  b->tx_len = (uint16_t)(b->tx_len - n);
  return n;
}

size_t pc_board_size(void) { return sizeof(pc_board_t); }
uint8_t pc_board_state(const pc_board_t *b) { return b->state; }
uint16_t pc_board_output(const pc_board_t *b, uint8_t channel) {
  return channel < PC_N_SERVOS ? b->out_cdeg[channel] : 0;
}
uint8_t pc_board_outputs_enabled(const pc_board_t *b) { return b->outputs_enabled; }
uint32_t pc_board_counter(const pc_board_t *b, uint8_t which) {
  switch (which) {
    case 0: return b->rx_ok;
    case 1: return b->rx_rejected;
    case 2: return b->noise_bytes;
    case 3: return b->actuations;
    case 4: return b->watchdog_trips;
    default: return 0;
  }
}
