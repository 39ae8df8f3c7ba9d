/* The mps2-an385 port: the board hooks on QEMU's Cortex-M3 (CMSDK UART0 at 0x40004000, SysTick
 * at the 25 MHz core clock), with the bench stand-in (bench/standin.h) for the servos.
 *
 * Receive: the UART0 RX interrupt (IRQ 0) moves each byte into the core's ring buffer; the main
 * loop decodes. Transmit: board_link_write() fills the UART while its one-byte buffer is free.
 * Time: SysTick counts the 25 MHz core clock through its whole 24-bit range (one wrap every
 * 0.67 s, counted by its interrupt); the microsecond clock is that count / 25. A SysTick that
 * interrupted every millisecond would lose time whenever two interrupts fell due before the first
 * was served (QEMU's vCPU thread descheduled on a busy host): measured 13 % slow here.
 * Diagnostics: once a second a text line on UART1 (0x40005000) with the core's counters and the
 * control tick's cost (`firmware/run qemu --diag FILE`; run with `--icount 5` to make that cost
 * count instructions, 32 ns each, rather than host time).
 * Sleep: between jobs the core sleeps in WFI; APB Timer0 (IRQ 8) is set as a one-shot to wake it
 * when the next control tick is due, and a received byte wakes it at once.
 */
#include <stdint.h>

#include "crawler_board.h"
#include "crawler_fw.h"
#include "standin.h"

#define CORE_HZ 25000000u
#define TICKS_PER_US (CORE_HZ / 1000000u)
#define SYSTICK_RELOAD 0xFFFFFFu /* the whole 24 bits: 2^24 core clocks per wrap */
#define WRAP_US 671088u          /* 2^24 / 25 = 671088 µs and 16 clocks */
#define WRAP_REM 16u

#define REG(addr) (*(volatile uint32_t *)(addr))
#define UART0 0x40004000u
#define UART_DATA REG(UART0 + 0x00u)
#define UART_STATE REG(UART0 + 0x04u)
#define UART_CTRL REG(UART0 + 0x08u)
#define UART_INTCLEAR REG(UART0 + 0x0Cu)
#define UART_BAUDDIV REG(UART0 + 0x10u)
#define UART1 0x40005000u
#define STATE_TXFULL 0x1u
#define STATE_RXFULL 0x2u
#define CTRL_TX_EN 0x1u
#define CTRL_RX_EN 0x2u
#define CTRL_RX_INTEN 0x8u
#define INT_RX 0x2u
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define SCB_ICSR REG(0xE000ED04u)
#define ICSR_PENDSTSET (1u << 26)
#define NVIC_ISER0 REG(0xE000E100u)
#define TIMER0 0x40000000u
#define TIMER_CTRL REG(TIMER0 + 0x00u)
#define TIMER_VALUE REG(TIMER0 + 0x04u)
#define TIMER_RELOAD REG(TIMER0 + 0x08u)
#define TIMER_INTCLEAR REG(TIMER0 + 0x0Cu)
#define TIMER_IRQ 8u
#define BAUD 1000000u

static volatile uint32_t wrap_us;  /* µs of every SysTick wrap so far … */
static volatile uint32_t wrap_rem; /* … and the core clocks left over (< 25) */

static const crawler_board_info_t info = {
    2u, 1u, 0u, 1u, {15.0f, 15.0f, 15.0f, 15.0f}, {10.0f, 10.0f, 10.0f, 10.0f},
    {1000.0f, 1000.0f, 1000.0f, 1000.0f}};

void SysTick_Handler(void);
void UART0RX_Handler(void);
void Timer0_Handler(void);

void SysTick_Handler(void)
{
    uint32_t rem = wrap_rem + WRAP_REM, us = wrap_us + WRAP_US;
    if (rem >= TICKS_PER_US) {
        rem -= TICKS_PER_US;
        us += 1u;
    }
    wrap_rem = rem;
    wrap_us = us;
}

void Timer0_Handler(void)
{
    TIMER_INTCLEAR = 1u;
    TIMER_CTRL = 0u; /* one-shot: it only had to wake the main loop */
}

void UART0RX_Handler(void)
{
    UART_INTCLEAR = INT_RX; /* first: a byte arriving while we read raises it again */
    while (UART_STATE & STATE_RXFULL) crawler_link_rx((uint8_t)UART_DATA);
}

const crawler_board_info_t *board_info(void) { return &info; }

uint32_t board_time_us(void)
{
    uint32_t us, rem, count;
    __asm volatile("cpsid i" ::: "memory");
    us = wrap_us;
    rem = wrap_rem;
    count = SYST_CVR;
    /* The counter wrapped but its interrupt has not run yet: count that wrap here. */
    if ((SCB_ICSR & ICSR_PENDSTSET) && count > SYSTICK_RELOAD / 2u) {
        rem += WRAP_REM;
        us += WRAP_US;
    }
    __asm volatile("cpsie i" ::: "memory");
    return us + (rem + (SYSTICK_RELOAD - count)) / TICKS_PER_US;
}

static void wake_in(uint32_t us)
{
    TIMER_CTRL = 0u;
    TIMER_RELOAD = us * TICKS_PER_US;
    TIMER_VALUE = us * TICKS_PER_US;
    TIMER_CTRL = 0x9u; /* enable, interrupt */
}

size_t board_link_write(const uint8_t *data, size_t len)
{
    size_t n = 0;
    while (n < len && !(UART_STATE & STATE_TXFULL)) UART_DATA = data[n++];
    return n;
}

void board_servo_command(unsigned servo, float position_mm, int powered)
{
    standin_command(servo, position_mm, powered, crawler_tick_time_us()); /* device time of the tick */
}

void board_servo_read(unsigned servo, float *position_mm, float *current_a)
{
    standin_read(servo, position_mm, current_a);
}

int board_odometry_mm(float *distance_mm)
{
    *distance_mm = standin_distance_mm();
    return 1;
}

int board_finish_line(uint32_t *time_us)
{
    (void)time_us;
    return 0;
}

float board_bus_voltage_v(void) { return 6.0f; }

static void diag_put(const char *text)
{
    while (*text) {
        while (REG(UART1 + 0x04u) & STATE_TXFULL) {
        }
        REG(UART1 + 0x00u) = (uint8_t)*text++;
    }
}

static void diag_num(const char *name, uint32_t v)
{
    char buf[12];
    int i = 11;
    buf[i] = '\0';
    do {
        buf[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v && i > 0);
    diag_put(name);
    diag_put(buf + i);
}

/* One line of counters, the tick's cost over the last interval: what a bench reads to see the
   firmware's own timing. */
static void diag_line(void)
{
    static uint32_t ticks_before, sum_before;
    crawler_stats_t *st = crawler_stats();
    uint32_t ticks = st->ticks - ticks_before, sum = st->tick_cost_sum_us - sum_before;
    diag_num("ticks=", ticks);
    diag_num(" ticks_late=", st->ticks_late);
    diag_num(" tick_max_us=", st->tick_cost_max_us);
    diag_num(" tick_mean_ns=", ticks ? (uint32_t)((uint64_t)sum * 1000u / ticks) : 0u);
    diag_num(" frames_in=", st->frames_in);
    diag_num(" frames_bad=", st->frames_bad);
    diag_num(" rx_overflow=", st->rx_overflow);
    diag_num(" tx_dropped=", st->tx_dropped);
    diag_put("\n");
    ticks_before = st->ticks;
    sum_before = st->tick_cost_sum_us;
    st->tick_cost_max_us = 0u;
}

int main(void)
{
    uint32_t next_diag_us;
    SYST_RVR = SYSTICK_RELOAD;
    SYST_CVR = 0u;
    SYST_CSR = 0x7u; /* core clock, interrupt, enable */
    /* The counter reads 0 until it first loads the reload value; a time read then would be a wrap
       ahead of the next one (the clock would step back 0.67 s and BOOT would last that long). */
    while (SYST_CVR == 0u) {
    }
    UART_BAUDDIV = CORE_HZ / BAUD;
    UART_CTRL = CTRL_TX_EN | CTRL_RX_EN | CTRL_RX_INTEN;
    REG(UART1 + 0x10u) = CORE_HZ / BAUD;
    REG(UART1 + 0x08u) = CTRL_TX_EN;
    NVIC_ISER0 = (1u << 0) | (1u << TIMER_IRQ); /* UART0 RX, Timer0 */
    standin_init(info.servo_count, board_time_us());
    crawler_init();
    next_diag_us = board_time_us() + 1000000u;
    for (;;) {
        uint32_t idle;
        crawler_poll();
        if ((int32_t)(board_time_us() - next_diag_us) >= 0) {
            next_diag_us += 1000000u;
            diag_line();
        }
        /* Sleep until the next tick or a received byte; with interrupts masked around the check,
           one that arrives in between still ends the WFI at once. */
        __asm volatile("cpsid i" ::: "memory");
        idle = crawler_idle_us();
        if (idle > 0u) {
            wake_in(idle);
            __asm volatile("wfi");
        }
        __asm volatile("cpsie i" ::: "memory");
    }
}
