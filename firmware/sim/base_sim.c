/*
 * base_sim.c - run the base firmware (the real ATmega2560 ELF) under simavr with its UART0 on a
 * pty, and report what the motor pins do, in simulated time.
 *
 * Usage: rover-base-sim [options] FIRMWARE.elf
 *   --fast              run free, as fast as the host allows (default: throttled to real time)
 *   --link PATH         also make PATH a symlink to the pty (one per instance, for parallel runs)
 *   --estop-at MS       assert the e-stop input at simulated time MS (repeatable)
 *   --estop-release-at MS  release it at MS (repeatable)
 *   --stop-at MS        exit at simulated time MS
 *   --battery-mv MV     battery voltage seen by the ADC (default 12600)
 *   --no-rx-lines       do not print rx lines
 *   --tx-lines          print the firmware's UART bytes as tx lines (implied by --lockstep)
 *   --lockstep          simulated time advances only on `run`/`until` commands (see below);
 *                       never throttled, stdin read only between runs, stdout flushed at each stop
 *
 * Output (stdout, one event per line; other lines, e.g. simavr's own chatter, must be ignored):
 *   pty PATH                        once, when the pty is ready (before simulation starts)
 *   out t_us=T left=L right=R en=E led=RGB lpwm=P ldir=D rpwm=P rdir=D servo=S1,S2,S3 relay=RRRR
 *                                   at start and whenever a motor, light, servo or relay output changes.
 *                                   L, R: signed per mille of full PWM (sign from the DIR pins);
 *                                   lpwm/rpwm: duty per mille read from Timer 4 (TCCR4A COM bits,
 *                                   OCR4A/B, ICR4) or the pin level when the compare output is
 *                                   off; E: motor enable pin; RGB: three 0/1 digits; S1..S3: servo
 *                                   pulse widths in us from Timer 5 (TCCR5A COM bits, OCR5A/B/C and
 *                                   the prescaler), 0 when its compare output is off; RRRR: the
 *                                   relay pins 0..3 as 0/1 digits
 *   rx t_us=T n=N                   N bytes (from the pty or `rx` commands) handed to UART0's
 *                                   input FIFO starting at time T
 *   tx t_us=T data=HEX              bytes the firmware sent on UART0, the first at time T
 *                                   (with --tx-lines or --lockstep; at most every 1 ms of
 *                                   simulated time, and before every `at` line)
 *   at t_us=T left=L right=R en=E   lockstep: simulation stopped at T (once at start, then once
 *                                   per run/until); every line about times <= T came before it
 *   estop t_us=T active=0|1         the e-stop input changed (by schedule or command)
 *   time t_us=T wall_lag_us=W       reply to `time`; W: how far simulation trails real time
 *   reset t_us=T                    the AVR reset itself (hardware watchdog)
 *   exit t_us=T reason=stop|quit|crash|done
 * Commands (stdin, one per line):
 *   estop 1 | estop 0               assert / release the e-stop input (active low pin)
 *   adc CH MV                       set analog input CH to MV millivolts
 *   time                            print a time line
 *   jump ADDR                       set the program counter to byte address ADDR (hex or
 *                                   decimal), e.g. avr-libc's `_exit` (cli; rjmp .) to hang the
 *                                   firmware and let its hardware watchdog reset it
 *   quit                            exit
 *   rx HEX                          queue bytes (hex, up to 8 KB a line) for UART0's input, as if
 *                                   they arrived on the pty now; they enter the UART's FIFO as it
 *                                   has room, so the firmware sees them at the baud rate
 *   run MS                          lockstep: run MS (decimal, may be fractional) milliseconds
 *                                   past the previous stop, then print an `at` line
 *   until T_US                      lockstep: run until simulated time T_US microseconds, then
 *                                   print an `at` line (at once if T_US is not in the future)
 *
 * Lockstep is deterministic: bytes queued by `rx` between two runs enter the UART at the start
 * of the next run, e-stop and ADC commands take effect at the stop time, and the same command
 * sequence gives the same output, byte for byte. The pty works in lockstep too, but bytes from
 * it are taken whenever the host delivers them, which is not deterministic. Stdin EOF while
 * stopped ends a lockstep run (reason=eof).
 *
 * The harness asks for SIGTERM when the thread that started it exits (PR_SET_PDEATHSIG is per
 * thread on Linux): start it from a thread that lives as long as the simulation.
 *
 * simavr does not model the PWM waveform of every timer mode, so the duty is read from the timer
 * registers on a 100 us sampling tick, not from PWM IRQs. The pty is served by this program (no
 * helper thread): bytes go into the UART only while simavr's UART input FIFO has room (XON/XOFF
 * IRQs), so the firmware sees them at the configured baud rate.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <inttypes.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_time.h"

#include "../pins.h"

#define SAMPLE_PERIOD_US 100
#define IO_EVERY_SAMPLES 10 /* pty and stdin every 1 ms of simulated time */
#define MAX_SCHEDULE 64
#define RX_BUF_SIZE 65536
#define TX_BUF_SIZE 8192
#define TXL_BUF_SIZE 4096 /* bytes per tx line at most */
#define STDIN_LINE_MAX (2 * 8192 + 64)

/* ATmega2560 data-space addresses (datasheet, register summary). */
#define REG_TCCR4A 0xA0
#define REG_ICR4L 0xA6
#define REG_OCR4AL 0xA8
#define REG_OCR4BL 0xAA
#define COM4A1_BIT 7
#define COM4B1_BIT 5
#define REG_TCCR5A 0x120
#define REG_TCCR5B 0x121
#define REG_OCR5AL 0x128
#define REG_OCR5BL 0x12A
#define REG_OCR5CL 0x12C
#define COM5A1_BIT 7
#define COM5B1_BIT 5
#define COM5C1_BIT 3

static const uint16_t port_reg[] = {
    /* 'A'..'H' -> PORTx data address */
    0x22, 0x25, 0x28, 0x2B, 0x2E, 0x31, 0x34, 0x102,
};

typedef struct {
    int left, right, en, led_r, led_g, led_b, lpwm, ldir, rpwm, rdir;
    int servo_us[3]; /* pulse width from Timer 5; 0 while the compare output is off */
    int relay[4];
} outputs_t;

typedef struct {
    uint32_t at_ms;
    int active;
} estop_event_t;

static avr_t *avr;
static int fast_mode = 0;
static int rx_lines = 1;
static int tx_lines = 0;
static int lockstep = 0;
static int lockstep_running = 0; /* lockstep: between a run/until and its stop */
static uint64_t run_target_us = 0;
static avr_cycle_count_t run_target_cycle = 0;
static int64_t stop_at_ms = -1;
static estop_event_t schedule[MAX_SCHEDULE];
static int schedule_len = 0;
static int estop_active = 0;
static avr_irq_t *estop_irq;
static avr_irq_t *uart_in_irq;
static int uart_xoff = 0;
static int pty_master = -1;
static int pty_slave = -1;
static char pty_path[128];
static char link_path[512];
static uint8_t rx_buf[RX_BUF_SIZE];
static size_t rx_len = 0, rx_pos = 0;
static uint8_t tx_buf[TX_BUF_SIZE];
static size_t tx_len = 0;
static uint8_t txl_buf[TXL_BUF_SIZE];
static size_t txl_len = 0;
static uint64_t txl_t_us = 0;
static outputs_t last_out;
static int have_last_out = 0;
static unsigned sample_count = 0;
static uint64_t last_tick_cycle = 0; /* when our tick last ran: a reset shows as ticks stopping */
static struct timespec wall_start;
static char stdin_line[STDIN_LINE_MAX];
static size_t stdin_len = 0;
static int stdin_overlong = 0;
static int stdin_open = 1;
static volatile sig_atomic_t got_signal = 0;
static const char *exit_reason = NULL;
static int64_t pending_jump = -1;

static uint64_t sim_us(void)
{
    return avr_cycles_to_usec(avr, avr->cycle);
}

static uint64_t wall_us(void)
{
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    return (uint64_t)(now.tv_sec - wall_start.tv_sec) * 1000000ULL + (uint64_t)(now.tv_nsec / 1000) -
           (uint64_t)(wall_start.tv_nsec / 1000);
}

static uint16_t reg16(uint16_t lo_addr)
{
    return (uint16_t)(avr->data[lo_addr] | (avr->data[lo_addr + 1] << 8));
}

static int pin_level(char port, int bit)
{
    return (avr->data[port_reg[port - 'A']] >> bit) & 1;
}

static int duty_permille(int com_connected, uint16_t ocr, int pin_high)
{
    if (!com_connected) {
        return pin_high ? 1000 : 0;
    }
    uint32_t top = (uint32_t)reg16(REG_ICR4L) + 1;
    if (top == 1) {
        return 0;
    }
    uint32_t o = ocr > top ? top : ocr;
    return (int)(o * 1000 / top);
}

/* A servo's pulse width in us from Timer 5: OCR5x counts at the prescaled clock (0 when the compare output is off
 * or the timer is stopped). */
static int servo_pulse_us(int com_bit, uint16_t ocr_lo_addr)
{
    static const int prescale[8] = {0, 1, 8, 64, 256, 1024, 0, 0};
    int div = prescale[avr->data[REG_TCCR5B] & 7];
    if (!((avr->data[REG_TCCR5A] >> com_bit) & 1) || div == 0) {
        return 0;
    }
    return (int)(((uint32_t)reg16(ocr_lo_addr) * (uint32_t)div + 8) / 16); /* 16 MHz: 16 cycles per us */
}

static outputs_t read_outputs(void)
{
    outputs_t o;
    memset(&o, 0, sizeof o); /* compared with memcmp: no padding garbage */
    uint8_t tccr4a = avr->data[REG_TCCR4A];
    o.lpwm = duty_permille((tccr4a >> COM4A1_BIT) & 1, reg16(REG_OCR4AL),
                           pin_level(PIN_LEFT_PWM_PORT, PIN_LEFT_PWM_BIT));
    o.rpwm = duty_permille((tccr4a >> COM4B1_BIT) & 1, reg16(REG_OCR4BL),
                           pin_level(PIN_RIGHT_PWM_PORT, PIN_RIGHT_PWM_BIT));
    o.ldir = pin_level(PIN_LEFT_DIR_PORT, PIN_LEFT_DIR_BIT);
    o.rdir = pin_level(PIN_RIGHT_DIR_PORT, PIN_RIGHT_DIR_BIT);
    o.left = o.ldir ? o.lpwm : -o.lpwm;
    o.right = o.rdir ? o.rpwm : -o.rpwm;
    o.en = pin_level(PIN_MOTOR_ENABLE_PORT, PIN_MOTOR_ENABLE_BIT);
    o.led_r = pin_level(PIN_LED_RED_PORT, PIN_LED_RED_BIT);
    o.led_g = pin_level(PIN_LED_GREEN_PORT, PIN_LED_GREEN_BIT);
    o.led_b = pin_level(PIN_LED_BLUE_PORT, PIN_LED_BLUE_BIT);
    o.servo_us[0] = servo_pulse_us(COM5A1_BIT, REG_OCR5AL);
    o.servo_us[1] = servo_pulse_us(COM5B1_BIT, REG_OCR5BL);
    o.servo_us[2] = servo_pulse_us(COM5C1_BIT, REG_OCR5CL);
    for (int i = 0; i < 4; ++i) {
        o.relay[i] = pin_level(PIN_RELAY_PORT, PIN_RELAY0_BIT + i);
    }
    return o;
}

static void report_outputs(void)
{
    outputs_t o = read_outputs();
    if (have_last_out && memcmp(&o, &last_out, sizeof o) == 0) {
        return;
    }
    last_out = o;
    have_last_out = 1;
    printf("out t_us=%" PRIu64 " left=%d right=%d en=%d led=%d%d%d lpwm=%d ldir=%d rpwm=%d rdir=%d"
           " servo=%d,%d,%d relay=%d%d%d%d\n",
           sim_us(), o.left, o.right, o.en, o.led_r, o.led_g, o.led_b, o.lpwm, o.ldir, o.rpwm, o.rdir,
           o.servo_us[0], o.servo_us[1], o.servo_us[2], o.relay[0], o.relay[1], o.relay[2], o.relay[3]);
}

static void set_estop(int active)
{
    estop_active = active;
    avr_raise_irq(estop_irq, active ? 0 : 1); /* active low */
    printf("estop t_us=%" PRIu64 " active=%d\n", sim_us(), active);
}

static void set_adc_mv(int channel, int mv)
{
    if (channel < 0 || channel > 15) {
        return;
    }
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + channel), (uint32_t)mv);
}

/* ---- UART <-> pty ---- */

static void flush_tx_line(void)
{
    static const char hex[] = "0123456789abcdef";
    static char text[2 * TXL_BUF_SIZE + 1];
    if (txl_len == 0) {
        return;
    }
    for (size_t i = 0; i < txl_len; ++i) {
        text[2 * i] = hex[txl_buf[i] >> 4];
        text[2 * i + 1] = hex[txl_buf[i] & 0xF];
    }
    text[2 * txl_len] = '\0';
    printf("tx t_us=%" PRIu64 " data=%s\n", txl_t_us, text);
    txl_len = 0;
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (tx_len < TX_BUF_SIZE) {
        tx_buf[tx_len++] = (uint8_t)value;
    } /* else dropped, as a real line with nobody listening would */
    if (tx_lines) {
        if (txl_len == TXL_BUF_SIZE) {
            flush_tx_line();
        }
        if (txl_len == 0) {
            txl_t_us = sim_us();
        }
        txl_buf[txl_len++] = (uint8_t)value;
    }
}

static void uart_xon_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value) {
        uart_xoff = 0;
    }
}

static void uart_xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uart_xoff = value ? 1 : 0;
}

static void make_raw(int fd)
{
    struct termios t;
    if (tcgetattr(fd, &t) == 0) {
        cfmakeraw(&t);
        tcsetattr(fd, TCSANOW, &t);
    }
}

static int open_pty(void)
{
    if (openpty(&pty_master, &pty_slave, pty_path, NULL, NULL) != 0) {
        perror("openpty");
        return -1;
    }
    make_raw(pty_slave);
    make_raw(pty_master);
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    /* Keeping the slave open means the master never sees a hang-up when clients come and go. */
    return 0;
}

/* Room left in the receive queue, after dropping what the UART already took. */
static size_t rx_room(void)
{
    if (rx_pos > 0) {
        memmove(rx_buf, rx_buf + rx_pos, rx_len - rx_pos);
        rx_len -= rx_pos;
        rx_pos = 0;
    }
    return sizeof rx_buf - rx_len;
}

static void write_pty(void)
{
    /* firmware -> client */
    if (tx_len > 0) {
        ssize_t n = write(pty_master, tx_buf, tx_len);
        if (n > 0) {
            memmove(tx_buf, tx_buf + n, tx_len - (size_t)n);
            tx_len -= (size_t)n;
        } else if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
            tx_len = 0; /* nobody reads: drop */
        }
    }
}

static void read_pty(void)
{
    /* client -> firmware: only when the queue is empty, so a fast writer cannot flood it */
    if (rx_pos == rx_len) {
        rx_pos = rx_len = 0;
        ssize_t n = read(pty_master, rx_buf, sizeof rx_buf < 8192 ? sizeof rx_buf : 8192);
        if (n > 0) {
            rx_len = (size_t)n;
        }
    }
}

/* Hand queued bytes to the UART while its input FIFO has room. */
static void feed_uart(void)
{
    size_t fed = 0;
    uint64_t t = sim_us();
    while (rx_pos < rx_len && !uart_xoff) {
        avr_raise_irq(uart_in_irq, rx_buf[rx_pos++]);
        ++fed;
    }
    if (fed > 0 && rx_lines) {
        printf("rx t_us=%" PRIu64 " n=%zu\n", t, fed);
    }
}

static void pump_pty(void)
{
    write_pty();
    read_pty();
    feed_uart();
}

static int hex_nibble(char c)
{
    if (c >= '0' && c <= '9') {
        return c - '0';
    }
    if (c >= 'a' && c <= 'f') {
        return c - 'a' + 10;
    }
    if (c >= 'A' && c <= 'F') {
        return c - 'A' + 10;
    }
    return -1;
}

/* `rx HEX`: queue the bytes for the UART (all or nothing). */
static void queue_rx_hex(const char *hex)
{
    size_t n = strlen(hex);
    while (n > 0 && (hex[n - 1] == ' ' || hex[n - 1] == '\r')) {
        --n;
    }
    if (n % 2 != 0) {
        printf("error rx: odd number of hex digits\n");
        return;
    }
    if (n / 2 > rx_room()) {
        printf("error rx: queue full, %zu bytes dropped\n", n / 2);
        return;
    }
    for (size_t i = 0; i < n; i += 2) {
        int hi = hex_nibble(hex[i]), lo = hex_nibble(hex[i + 1]);
        if (hi < 0 || lo < 0) {
            printf("error rx: bad hex digit\n");
            return; /* the bytes before it stay queued: the line was malformed anyway */
        }
        rx_buf[rx_len++] = (uint8_t)(hi << 4 | lo);
    }
}

/* ---- lockstep ---- */

static void print_at(void)
{
    report_outputs();
    flush_tx_line();
    printf("at t_us=%" PRIu64 " left=%d right=%d en=%d\n", sim_us(), last_out.left, last_out.right, last_out.en);
    fflush(stdout);
}

static void start_run(uint64_t target_us)
{
    if (target_us < run_target_us) {
        target_us = run_target_us; /* never backwards: keeps `run` on its grid */
    }
    run_target_us = target_us;
    run_target_cycle = (avr_cycle_count_t)(target_us * (uint64_t)avr->frequency / 1000000ULL);
    if (avr->cycle >= run_target_cycle) {
        print_at(); /* nothing to run */
        return;
    }
    lockstep_running = 1;
    feed_uart(); /* bytes queued while stopped arrive now */
}

/* ---- stdin commands ---- */

static void handle_command(char *line)
{
    int a, b;
    if (sscanf(line, "estop %d", &a) == 1) {
        set_estop(a != 0);
    } else if (sscanf(line, "adc %d %d", &a, &b) == 2) {
        set_adc_mv(a, b);
    } else if (strncmp(line, "time", 4) == 0) {
        int64_t lag = (int64_t)wall_us() - (int64_t)sim_us();
        printf("time t_us=%" PRIu64 " wall_lag_us=%" PRId64 "\n", sim_us(), lag);
    } else if (strncmp(line, "jump ", 5) == 0) {
        char *end = NULL;
        unsigned long addr = strtoul(line + 5, &end, 0);
        if (end == line + 5 || addr > avr->flashend) {
            printf("error bad address: %s\n", line + 5);
        } else {
            pending_jump = (int64_t)addr; /* applied between instructions, in main() */
        }
    } else if (strncmp(line, "quit", 4) == 0) {
        exit_reason = "quit";
    } else if (strncmp(line, "rx ", 3) == 0) {
        queue_rx_hex(line + 3);
    } else if (strncmp(line, "run ", 4) == 0 || strncmp(line, "until ", 6) == 0) {
        char *end = NULL;
        int is_run = line[0] == 'r';
        const char *arg = line + (is_run ? 4 : 6);
        double v = strtod(arg, &end);
        if (!lockstep) {
            printf("error %s needs --lockstep\n", is_run ? "run" : "until");
        } else if (end == arg || v < 0) {
            printf("error bad time: %s\n", arg);
        } else {
            /* run: on the grid of requested stops, so repeated runs never drift */
            start_run(is_run ? run_target_us + (uint64_t)(v * 1000.0 + 0.5) : (uint64_t)(v + 0.5));
        }
    } else if (line[0] != '\0') {
        printf("error unknown command: %s\n", line);
    }
}

static char stdin_chunk[4096];
static size_t stdin_chunk_len = 0, stdin_chunk_pos = 0;

/* Handle buffered stdin lines; in lockstep, stop after the one that starts a run. */
static void handle_stdin_chunk(void)
{
    while (stdin_chunk_pos < stdin_chunk_len) {
        char c = stdin_chunk[stdin_chunk_pos++];
        if (c == '\n') {
            stdin_line[stdin_len] = '\0';
            if (stdin_overlong) {
                printf("error line too long\n");
            } else {
                handle_command(stdin_line);
            }
            stdin_len = 0;
            stdin_overlong = 0;
            if (lockstep && lockstep_running) {
                return; /* the rest waits for the next stop: deterministic */
            }
        } else if (stdin_len + 1 < sizeof stdin_line) {
            stdin_line[stdin_len++] = c;
        } else {
            stdin_overlong = 1;
        }
    }
}

/* Read and handle stdin lines; wait up to timeout_ms for input (0: only what is there). */
static void pump_stdin_wait(int timeout_ms)
{
    handle_stdin_chunk();
    if (!stdin_open || (lockstep && lockstep_running)) {
        return;
    }
    struct pollfd p = {STDIN_FILENO, POLLIN, 0};
    int first = 1;
    while (poll(&p, 1, first ? timeout_ms : 0) > 0 && (p.revents & (POLLIN | POLLHUP))) {
        first = 0;
        ssize_t n = read(STDIN_FILENO, stdin_chunk, sizeof stdin_chunk);
        if (n <= 0) {
            stdin_open = 0; /* EOF: real time keeps running (the parent ends us with a signal) */
            return;
        }
        stdin_chunk_len = (size_t)n;
        stdin_chunk_pos = 0;
        handle_stdin_chunk();
        if (lockstep && lockstep_running) {
            return;
        }
    }
}

static void pump_stdin(void)
{
    pump_stdin_wait(0);
}

/* Lockstep: stopped, handle commands until one starts a run (or we must exit). */
static void wait_for_run(void)
{
    while (!lockstep_running && !exit_reason && !got_signal) {
        if (!stdin_open && stdin_chunk_pos == stdin_chunk_len) {
            exit_reason = "eof";
            return;
        }
        pump_stdin_wait(200);
        fflush(stdout);
    }
}

/* ---- the tick ---- */

static void throttle(void)
{
    if (fast_mode || lockstep) {
        return;
    }
    uint64_t s = sim_us(), w = wall_us();
    if (s > w + 500) {
        uint64_t ahead = s - w;
        struct timespec ts = {(time_t)(ahead / 1000000ULL), (long)(ahead % 1000000ULL) * 1000L};
        nanosleep(&ts, NULL);
    }
}

static avr_cycle_count_t tick(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    last_tick_cycle = avr->cycle;
    report_outputs();
    if (++sample_count % IO_EVERY_SAMPLES == 0) {
        uint64_t now_ms = sim_us() / 1000;
        for (int i = 0; i < schedule_len; ++i) {
            if (schedule[i].at_ms == now_ms) {
                set_estop(schedule[i].active);
            }
        }
        pump_pty();
        if (tx_lines) {
            flush_tx_line();
        }
        if (stop_at_ms >= 0 && (int64_t)now_ms >= stop_at_ms && !exit_reason) {
            exit_reason = "stop";
        }
        if (!lockstep) {
            pump_stdin();
            fflush(stdout); /* lockstep: at each stop */
            throttle();
        }
    }
    return when + avr_usec_to_cycles(avr, SAMPLE_PERIOD_US);
}

/* The firmware idles (SLEEP) between interrupts. simavr's default sleep callback usleep()s the
 * sleeping time in wall time; here time is paced by throttle() (real-time mode) or not at all
 * (lockstep, fast), so a sleep just lets simulated time jump to the next event. */
static void skip_sleep(struct avr_t *a, avr_cycle_count_t how_long)
{
    (void)a;
    (void)how_long;
}

static void on_signal(int sig)
{
    (void)sig;
    got_signal = 1;
}

static void usage(const char *argv0)
{
    fprintf(stderr,
            "usage: %s [--fast] [--link PATH] [--estop-at MS]... [--estop-release-at MS]...\n"
            "          [--stop-at MS] [--battery-mv MV] [--no-rx-lines] [--tx-lines] [--lockstep]\n"
            "          FIRMWARE.elf\n",
            argv0);
}

static int add_schedule(const char *ms, int active)
{
    if (schedule_len >= MAX_SCHEDULE) {
        fprintf(stderr, "too many e-stop events\n");
        return -1;
    }
    schedule[schedule_len].at_ms = (uint32_t)strtoul(ms, NULL, 10);
    schedule[schedule_len].active = active;
    ++schedule_len;
    return 0;
}

int main(int argc, char **argv)
{
    const char *elf_path = NULL;
    int battery_mv = 12600;
    for (int i = 1; i < argc; ++i) {
        const char *arg = argv[i];
        const char *val = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(arg, "--fast")) {
            fast_mode = 1;
        } else if (!strcmp(arg, "--no-rx-lines")) {
            rx_lines = 0;
        } else if (!strcmp(arg, "--tx-lines")) {
            tx_lines = 1;
        } else if (!strcmp(arg, "--lockstep")) {
            lockstep = 1;
            tx_lines = 1;
        } else if (!strcmp(arg, "--link") && val) {
            snprintf(link_path, sizeof link_path, "%s", val);
            ++i;
        } else if (!strcmp(arg, "--estop-at") && val) {
            if (add_schedule(val, 1) != 0) {
                return 2;
            }
            ++i;
        } else if (!strcmp(arg, "--estop-release-at") && val) {
            if (add_schedule(val, 0) != 0) {
                return 2;
            }
            ++i;
        } else if (!strcmp(arg, "--stop-at") && val) {
            stop_at_ms = strtoll(val, NULL, 10);
            ++i;
        } else if (!strcmp(arg, "--battery-mv") && val) {
            battery_mv = atoi(val);
            ++i;
        } else if (arg[0] == '-') {
            usage(argv[0]);
            return 2;
        } else {
            elf_path = arg;
        }
    }
    if (!elf_path) {
        usage(argv[0]);
        return 2;
    }
    /* Lockstep output is read at each stop: buffer it fully, flush there (fewer syscalls). */
    setvbuf(stdout, NULL, lockstep ? _IOFBF : _IOLBF, lockstep ? 1 << 16 : 0);
    prctl(PR_SET_PDEATHSIG, SIGTERM); /* do not outlive the test or simulator that started us */
    /* No SA_RESTART: a signal must interrupt a lockstep wait for stdin. */
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf_path, &fw) != 0) {
        fprintf(stderr, "cannot read firmware %s\n", elf_path);
        return 1;
    }
    if (!fw.mmcu[0]) {
        snprintf(fw.mmcu, sizeof fw.mmcu, "atmega2560");
    }
    if (!fw.frequency) {
        fw.frequency = 16000000;
    }
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) {
        fprintf(stderr, "simavr does not know mcu %s\n", fw.mmcu);
        return 1;
    }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->sleep = skip_sleep;
    avr->vcc = avr->avcc = avr->aref = (uint32_t)ADC_REF_MV;

    /* UART0: no stdio echo, no polling sleeps; bytes through our hooks. */
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POOL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook,
                            NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_hook,
                            NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_hook, NULL);

    estop_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(PIN_ESTOP_PORT), PIN_ESTOP_BIT);
    avr_raise_irq(estop_irq, 1); /* released: the pull-up holds it high */
    set_adc_mv(PIN_BATTERY_ADC, (int)(battery_mv * BATTERY_DIVIDER_DEN / BATTERY_DIVIDER_NUM));
    set_adc_mv(PIN_LEFT_CURRENT_ADC, (int)CURRENT_ZERO_MV);
    set_adc_mv(PIN_RIGHT_CURRENT_ADC, (int)CURRENT_ZERO_MV);

    if (open_pty() != 0) {
        return 1;
    }
    if (link_path[0]) {
        unlink(link_path);
        if (symlink(pty_path, link_path) != 0) {
            fprintf(stderr, "cannot link %s -> %s: %s\n", link_path, pty_path, strerror(errno));
            return 1;
        }
    }
    printf("pty %s\n", pty_path);
    fflush(stdout);

    clock_gettime(CLOCK_MONOTONIC, &wall_start);
    avr_cycle_timer_register_usec(avr, SAMPLE_PERIOD_US, tick, NULL);

    int state = cpu_Running;
    unsigned long steps = 0;
    if (lockstep) {
        print_at(); /* t=0, before the first instruction */
    }
    while (!exit_reason && !got_signal) {
        if (lockstep) {
            if (lockstep_running && avr->cycle >= run_target_cycle) {
                lockstep_running = 0;
                print_at();
            }
            if (!lockstep_running) {
                wait_for_run();
                continue;
            }
        }
        if (pending_jump >= 0) {
            avr->pc = (avr_flashaddr_t)pending_jump;
            printf("jump t_us=%" PRIu64 " pc=0x%" PRIx64 "\n", sim_us(), (uint64_t)pending_jump);
            pending_jump = -1;
        }
        state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            exit_reason = state == cpu_Crashed ? "crash" : "done";
            break;
        }
        /* The timer's status is 0 both when it is gone and when it is one cycle overdue (a wake
         * from SLEEP lands just past it), so also require that ticks have stopped. */
        if ((++steps & 0x3FF) == 0 && avr->cycle - last_tick_cycle > 2 * avr_usec_to_cycles(avr, SAMPLE_PERIOD_US)
            && avr_cycle_timer_status(avr, tick, NULL) == 0) {
            /* avr_reset() (hardware watchdog) drops cycle timers and pin levels: restore ours. */
            printf("reset t_us=%" PRIu64 "\n", sim_us());
            /* The reset cleared the PIN register but not the IRQ's cached value; make the raise
             * count as a change (a rising edge for a released input: INT4 fires on falling). */
            estop_irq->value = estop_active ? 1 : 0;
            avr_raise_irq(estop_irq, estop_active ? 0 : 1);
            avr_cycle_timer_register_usec(avr, SAMPLE_PERIOD_US, tick, NULL);
        }
    }
    printf("exit t_us=%" PRIu64 " reason=%s\n", sim_us(), exit_reason ? exit_reason : "signal");
    fflush(stdout);
    if (link_path[0]) {
        unlink(link_path);
    }
    return state == cpu_Crashed ? 1 : 0;
}
