/*
 * board_sim: runs the continuum_servo firmware ELF on a simulated ATmega2560 (simavr) and records
 * what a servo would see.
 *
 *   board_sim FIRMWARE.elf LOG [--speed S] [--max-s T] [--freq HZ]
 *
 * - UART0 is bridged to a pseudo-terminal (simavr's uart_pty part); the line "PTY <path>" is
 *   printed on stdout (then flushed) once the board runs, so a host can open it like /dev/ttyACM0.
 * - Simulated time is throttled to S simulated seconds per wall-clock second (default 1.0: a host
 *   that paces itself on the wall clock sees the board at its real speed; 0: as fast as possible).
 * - The simulation ends after T simulated seconds (default 600), or on SIGTERM/SIGINT.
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
 *
 * Servo channels 0..5 are Arduino Mega pins 5, 2, 3, 6, 7, 8 = PE3, PE4, PE5 (OC3A/B/C) and
 * PH3, PH4, PH5 (OC4A/B/C), as in continuum_servo.ino.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <signal.h>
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

static const char CH_PORT[N_CH] = {'E', 'E', 'E', 'H', 'H', 'H'};
static const int CH_BIT[N_CH] = {3, 4, 5, 3, 4, 5};

static FILE *logf;
static avr_t *avr;
static volatile sig_atomic_t stop_requested;
static int level[N_CH];
static avr_cycle_count_t rise[N_CH];
static int have_rise[N_CH];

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
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  fprintf(logf, "T %llu %02x\n", (unsigned long long)avr->cycle, value & 0xFF);
}

static double wall_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void usage(void) {
  fprintf(stderr, "usage: board_sim FIRMWARE.elf LOG [--speed S] [--max-s T] [--freq HZ]\n");
  exit(2);
}

int main(int argc, char **argv) {
  elf_firmware_t fw;
  uart_pty_t pty;
  double speed = 1.0, max_s = 600.0, t0;
  uint32_t freq = 16000000;
  avr_cycle_count_t next_ms, cycles_per_ms, max_cycles;
  int i;

  if (argc < 3) usage();
  for (i = 3; i < argc; i++) {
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

  uart_pty_init(avr, &pty);
  uart_pty_connect(&pty, '0');
  printf("PTY %s\n", pty.pty.slavename);
  fflush(stdout);

  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  cycles_per_ms = freq / 1000;
  next_ms = cycles_per_ms;
  max_cycles = (avr_cycle_count_t)(max_s * (double)freq);
  t0 = wall_s();
  while (!stop_requested) {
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
      if (speed > 0) {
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
