/*
 * board_sim: runs the continuum_servo firmware ELF on a simulated ATmega2560 (simavr) and records
 * what a servo would see.
 *
 *   board_sim FIRMWARE.elf LOG [--speed S] [--max-s T] [--freq HZ] [--gate]
 *
 * - UART0 is bridged to a pseudo-terminal (simavr's uart_pty part); the line "PTY <path>" is
 *   printed on stdout (then flushed) once the board runs, so a host can open it like /dev/ttyACM0.
 * - Simulated time is throttled to S simulated seconds per wall-clock second (default 1.0: a host
 *   that paces itself on the wall clock sees the board at its real speed; 0: as fast as possible).
 * - The simulation ends after T simulated seconds (default 600), or on SIGTERM/SIGINT.
 * - --gate (lock step with a host-side simulation): simulated time advances only up to a barrier,
 *   and while the link is talking; otherwise the CPU waits (wall time passes, simulated time does
 *   not). The barrier starts at cycle 0 and is raised by lines "B <cycle>" on stdin (EOF on stdin
 *   ends the simulation). The link is talking while bytes from the host wait to enter UART0, for
 *   GATE_TALK_MS of simulated time after a host byte entered UART0 (long enough for the longest
 *   frame, 64 bytes fill the UART's input FIFO: 5.6 ms at 115200 baud, to be received and
 *   answered), and until the firmware's reply is out: GATE_QUIET_US after its last byte, which
 *   ends the talk. The host sends its next request only after that reply, so it always finds the
 *   CPU stopped, and a run does not depend on the host's wall-clock timing. In this mode the pty bridge is this program's own, single-threaded one (simavr's
 *   uart_pty hands bytes over from a thread of its own, which in lock step left replies unsent
 *   until the host wrote again): host bytes are read from the pty and handed to UART0 by a cycle
 *   timer every GATE_POLL_US of simulated time, in the CPU's thread; the firmware's bytes are
 *   written to the pty once UART0 has been quiet for GATE_QUIET_US of simulated time (or the CPU
 *   stopped), a whole reply in one write, so the host's 20 ms inter-byte timeout (wall time) does
 *   not depend on how fast this machine simulates. The speed limit and simavr's sleep while
 *   firmware polls the UART do not apply.
 *
 * LOG gets one event per line, all times in CPU cycles since power-up (HZ cycles per second):
 *   FREQ <hz>                         first line
 *   W <ch> <rise_cycle> <high_cycles> a complete high pulse on servo channel ch (0..5) ended
 *   R <cycle> <byte>                  a byte entered UART0's receiver (host -> board), hex
 *   T <cycle> <byte>                  the firmware transmitted a byte on UART0 (board -> host), hex
 *   X <cycle> <mcusr>                 the CPU restarted at the reset vector (MCUSR in hex; 0x08 is
 *                                     a watchdog reset)
 *   C <cycle>                         simulated time passed another millisecond (the log is
 *                                     flushed with each of these lines)
 *   P <cycle>                         --gate: the CPU stopped at this cycle (barrier reached and
 *                                     the link quiet); flushed
 *
 * Servo channels 0..5 are Arduino Mega pins 5, 2, 3, 6, 7, 8 = PE3, PE4, PE5 (OC3A/B/C) and
 * PH3, PH4, PH5 (OC4A/B/C), as in continuum_servo.ino.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <termios.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>
#include <simavr/parts/uart_pty.h>

#define N_CH 6
#define MCUSR_ADDR 0x54 /* data-space address of MCUSR on the ATmega2560 */
#define GATE_TALK_MS 10  /* --gate: simulated ms the CPU keeps running after a byte on UART0 */
#define GATE_POLL_US 250  /* --gate: simulated us between two looks at the pty for host bytes */
#define GATE_QUIET_US 500 /* --gate: UART0 quiet this long (simulated us): the reply is complete */

static const char CH_PORT[N_CH] = {'E', 'E', 'E', 'H', 'H', 'H'};
static const int CH_BIT[N_CH] = {3, 4, 5, 3, 4, 5};

static FILE *logf;
static avr_t *avr;
static volatile sig_atomic_t stop_requested;
static int level[N_CH];
static avr_cycle_count_t rise[N_CH];
static int have_rise[N_CH];
/* --gate: the CPU runs while cycle < talk_until (set by the UART hooks) or cycle < barrier. */
static avr_cycle_count_t talk_until;
static avr_cycle_count_t talk_cycles, quiet_cycles;
/* --gate: the single-threaded pty bridge */
static int gate;
static int pty_master = -1;
static avr_irq_t *uart_input;
static int uart_xon = 1;
static uint8_t host_buf[4096]; /* bytes read from the pty, not yet handed to UART0 */
static size_t host_len, host_done;
static uint8_t board_buf[4096]; /* bytes the firmware sent, not yet written to the pty */
static size_t board_len;
static avr_cycle_count_t last_tx_cycle;

static void on_signal(int sig) {
  (void)sig;
  stop_requested = 1;
}

static void pin_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  int ch = (int)(intptr_t)param;
  int v = value ? 1 : 0;
  (void)irq;
  if (v == level[ch]) return;
  level[ch] = v;
  if (v) {
    rise[ch] = avr->cycle;
    have_rise[ch] = 1;
  } else if (have_rise[ch]) {
    fprintf(logf, "W %d %llu %llu\n", ch, (unsigned long long)rise[ch],
            (unsigned long long)(avr->cycle - rise[ch]));
    have_rise[ch] = 0;
  }
}

static void uart_in_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  fprintf(logf, "R %llu %02x\n", (unsigned long long)avr->cycle, value & 0xFF);
  talk_until = avr->cycle + talk_cycles;
}

/* --gate: write what the firmware sent to the pty (what does not fit now is kept for later). */
static void flush_board_bytes(void) {
  while (board_len > 0) {
    ssize_t n = write(pty_master, board_buf, board_len);
    if (n <= 0) return; /* EAGAIN: the host is not reading; EIO: no host has the port open */
    memmove(board_buf, board_buf + n, board_len - (size_t)n);
    board_len -= (size_t)n;
  }
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  fprintf(logf, "T %llu %02x\n", (unsigned long long)avr->cycle, value & 0xFF);
  /* a reply ends the talk: the CPU stops once it is out, at a point that does not depend on when
   * the host, in wall time, sends its next request */
  talk_until = avr->cycle + quiet_cycles;
  if (gate && board_len < sizeof(board_buf)) {
    board_buf[board_len++] = (uint8_t)value;
    last_tx_cycle = avr->cycle;
  }
}

/* --gate: read the host's bytes waiting on the pty (non-blocking); returns how many wait now. */
static size_t read_host_bytes(void) {
  if (host_done == host_len) host_done = host_len = 0;
  if (host_len < sizeof(host_buf)) {
    ssize_t n = read(pty_master, host_buf + host_len, sizeof(host_buf) - host_len);
    if (n > 0) host_len += (size_t)n;
  }
  return host_len - host_done;
}

static void uart_xon_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)value;
  (void)param;
  uart_xon = 1;
}

static void uart_xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)value;
  (void)param;
  uart_xon = 0;
}

/* --gate: every GATE_POLL_US of simulated time, hand the host's bytes to UART0 while it has room. */
static avr_cycle_count_t bridge_timer(struct avr_t *a, avr_cycle_count_t when, void *param) {
  (void)a;
  (void)param;
  read_host_bytes();
  while (uart_xon && host_done < host_len) avr_raise_irq(uart_input, host_buf[host_done++]);
  if (avr->cycle - last_tx_cycle >= quiet_cycles) flush_board_bytes();
  return when + (avr_cycle_count_t)GATE_POLL_US * (avr->frequency / 1000000);
}

/* --gate: open the pty (raw, non-blocking master; the slave end stays open here so the port
 * survives the host closing it) and connect it to UART0. Returns 0 or -1 (message on stderr). */
static int gate_bridge_init(char *slavename) {
  int slave;
  struct termios tio;
  if (openpty(&pty_master, &slave, slavename, NULL, NULL) != 0) {
    fprintf(stderr, "board_sim: cannot open a pty: %s\n", strerror(errno));
    return -1;
  }
  tcgetattr(pty_master, &tio);
  cfmakeraw(&tio);
  tcsetattr(pty_master, TCSANOW, &tio);
  tcgetattr(slave, &tio);
  cfmakeraw(&tio);
  tcsetattr(slave, TCSANOW, &tio);
  fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  /* no console echo of the binary stream; and no usleep() while firmware polls a UART status
   * register (simavr's CPU saver): in lock step waiting is the gate's job, and the sleeps only
   * stretch a reply over wall time until the host's 20 ms inter-byte timeout drops it */
  flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  uart_input = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff_hook, NULL);
  avr_cycle_timer_register(avr, (avr_cycle_count_t)GATE_POLL_US * (avr->frequency / 1000000), bridge_timer, NULL);
  return 0;
}

static double wall_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void usage(void) {
  fprintf(stderr, "usage: board_sim FIRMWARE.elf LOG [--speed S] [--max-s T] [--freq HZ] [--gate]\n");
  exit(2);
}

/* --gate: read the "B <cycle>" lines waiting on stdin (non-blocking) and raise the barrier.
 * Returns 0, or -1 on EOF or a malformed line (the simulation then ends). */
static int read_gate_commands(avr_cycle_count_t *barrier) {
  static char buf[256];
  static size_t len;
  for (;;) {
    ssize_t n = read(STDIN_FILENO, buf + len, sizeof(buf) - 1 - len);
    if (n == 0) return -1;
    if (n < 0) return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -1;
    len += (size_t)n;
    buf[len] = '\0';
    char *line = buf, *nl;
    while ((nl = strchr(line, '\n')) != NULL) {
      unsigned long long c;
      *nl = '\0';
      if (sscanf(line, "B %llu", &c) != 1) {
        fprintf(stderr, "board_sim: bad gate command '%s' (expected 'B <cycle>')\n", line);
        return -1;
      }
      if ((avr_cycle_count_t)c > *barrier) *barrier = (avr_cycle_count_t)c;
      line = nl + 1;
    }
    len = strlen(line);
    memmove(buf, line, len);
    if (len >= sizeof(buf) - 1) {
      fprintf(stderr, "board_sim: gate command too long\n");
      return -1;
    }
  }
}

int main(int argc, char **argv) {
  elf_firmware_t fw;
  uart_pty_t pty;
  double speed = 1.0, max_s = 600.0, t0;
  uint32_t freq = 16000000;
  avr_cycle_count_t next_ms, cycles_per_ms, max_cycles, barrier = 0;
  char slavename[64];
  int i, paused = 0;

  if (argc < 3) usage();
  for (i = 3; i < argc; i++) {
    if (!strcmp(argv[i], "--gate")) {
      gate = 1;
      continue;
    }
    if (i + 1 >= argc) usage();
    if (!strcmp(argv[i], "--speed")) speed = atof(argv[++i]);
    else if (!strcmp(argv[i], "--max-s")) max_s = atof(argv[++i]);
    else if (!strcmp(argv[i], "--freq")) freq = (uint32_t)strtoul(argv[++i], NULL, 10);
    else usage();
  }
  if (speed < 0 || max_s <= 0 || freq < 1000000) usage();

  memset(&fw, 0, sizeof(fw));
  if (elf_read_firmware(argv[1], &fw) != 0) {
    fprintf(stderr, "board_sim: cannot read the firmware ELF %s\n", argv[1]);
    return 1;
  }
  avr = avr_make_mcu_by_name("atmega2560");
  if (!avr) {
    fprintf(stderr, "board_sim: this simavr has no atmega2560 core\n");
    return 1;
  }
  avr_init(avr);
  avr->log = LOG_ERROR;
  avr_load_firmware(avr, &fw);
  avr->frequency = freq; /* the ELF built by arduino-builder carries no .mmcu section: set it here */

  logf = fopen(argv[2], "w");
  if (!logf) {
    fprintf(stderr, "board_sim: cannot write the log %s: %s\n", argv[2], strerror(errno));
    return 1;
  }
  fprintf(logf, "FREQ %lu\n", (unsigned long)freq);

  for (i = 0; i < N_CH; i++) {
    avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(CH_PORT[i]), CH_BIT[i]);
    if (!irq) {
      fprintf(stderr, "board_sim: no IRQ for pin P%c%d\n", CH_PORT[i], CH_BIT[i]);
      return 1;
    }
    avr_irq_register_notify(irq, pin_hook, (void *)(intptr_t)i);
  }
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), uart_in_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);

  if (gate) {
    if (gate_bridge_init(slavename) != 0) return 1;
  } else {
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    snprintf(slavename, sizeof(slavename), "%s", pty.pty.slavename);
  }
  printf("PTY %s\n", slavename);
  fflush(stdout);

  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  cycles_per_ms = freq / 1000;
  talk_cycles = (avr_cycle_count_t)GATE_TALK_MS * cycles_per_ms;
  quiet_cycles = (avr_cycle_count_t)GATE_QUIET_US * (freq / 1000000);
  if (gate && fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK) != 0) {
    fprintf(stderr, "board_sim: cannot make stdin non-blocking: %s\n", strerror(errno));
    return 1;
  }
  next_ms = cycles_per_ms;
  max_cycles = (avr_cycle_count_t)(max_s * (double)freq);
  t0 = wall_s();
  while (!stop_requested) {
    if (gate && avr->cycle >= barrier && avr->cycle >= talk_until) {
      if (read_gate_commands(&barrier) != 0) break;
      if (read_host_bytes() > 0) talk_until = avr->cycle + talk_cycles;
      if (avr->cycle >= barrier && avr->cycle >= talk_until) {
        struct pollfd fds[2] = {{STDIN_FILENO, POLLIN, 0}, {pty_master, POLLIN, 0}};
        if (!paused) {
          fprintf(logf, "P %llu\n", (unsigned long long)avr->cycle);
          fflush(logf);
          paused = 1;
        }
        flush_board_bytes();
        poll(fds, 2, 1); /* wake on a gate command or host bytes (1 ms at most) */
        continue;
      }
    }
    paused = 0;
    avr_flashaddr_t pc_before = avr->pc;
    int state = avr_run(avr);
    if (state == cpu_Done || state == cpu_Crashed) {
      fprintf(logf, "E %llu state=%d\n", (unsigned long long)avr->cycle, state);
      break;
    }
    if (avr->pc == 0 && pc_before != 0) {
      fprintf(logf, "X %llu %02x\n", (unsigned long long)avr->cycle, avr->data[MCUSR_ADDR]);
    }
    if (avr->cycle >= next_ms) {
      fprintf(logf, "C %llu\n", (unsigned long long)avr->cycle);
      fflush(logf);
      next_ms += cycles_per_ms;
      if (avr->cycle >= max_cycles) break;
      if (speed > 0 && !gate) {
        double ahead = (double)avr->cycle / ((double)freq * speed) - (wall_s() - t0);
        if (ahead > 0.002) {
          struct timespec ts;
          ts.tv_sec = (time_t)ahead;
          ts.tv_nsec = (long)((ahead - (double)ts.tv_sec) * 1e9);
          nanosleep(&ts, NULL);
        }
      }
    }
  }
  fflush(logf);
  fclose(logf);
  _exit(0); /* uart_pty_stop() can block on its I/O thread; the process ending closes the pty */
}
