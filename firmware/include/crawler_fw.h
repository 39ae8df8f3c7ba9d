/* The portable firmware core: what a port's main() calls.
 *
 *     int main(void) { board_setup(); crawler_init(); for (;;) { crawler_poll(); sleep_until_irq(); } }
 *
 * crawler_link_rx() is the only function that may be called from an interrupt; everything else
 * runs in the main loop. The core keeps all its state in static, fixed-size storage.
 */
#ifndef CRAWLER_FW_H
#define CRAWLER_FW_H

#include <stddef.h>
#include <stdint.h>

#define CRAWLER_FW_VERSION_MAJOR 1u
#define CRAWLER_FW_VERSION_MINOR 0u
#define CRAWLER_FW_VERSION_PATCH 0u

/* The control period: the oscillator, limits, sampling and the watchdog run every tick. The spec
 * allows 500 to 2000 us (`make TICK_US=500|2000`); a period that does not divide a second evenly
 * would leave the 100 Hz Odometry and the telemetry rates without whole ticks. */
#ifndef CRAWLER_TICK_US
#define CRAWLER_TICK_US 1000u
#endif
#if CRAWLER_TICK_US < 500u || CRAWLER_TICK_US > 2000u || 10000u % CRAWLER_TICK_US != 0u
#error "CRAWLER_TICK_US: the spec allows 500..2000 us, and 100 Hz Odometry needs it to divide 10 ms"
#endif

/* Ring buffer sizes (powers of two). RX holds what arrives between two polls; TX holds about
 * 40 ms of telemetry at 1 kHz × 2 servos, so a slow link loses frames only after that. */
#ifndef CRAWLER_RX_RING
#define CRAWLER_RX_RING 256u
#endif
#ifndef CRAWLER_TX_RING
#define CRAWLER_TX_RING 1024u
#endif

/* A main loop that falls further behind than this many ticks skips the rest (counted) instead of
 * running them in a burst; below it, missed ticks are run at once, so the oscillator and the sample
 * clock keep device time. A Linux process, which the scheduler may stop for a while, sets it high
 * (with a TX ring large enough for the burst); a microcontroller never falls behind that far. */
#ifndef CRAWLER_MAX_CATCH_UP_TICKS
#define CRAWLER_MAX_CATCH_UP_TICKS 50u
#endif

/* Reset the core (as at power-on): state BOOT, then IDLE with fault bit RESET. */
void crawler_init(void);

/* One received link byte (interrupt-safe: a single producer, the main loop is the consumer). */
void crawler_link_rx(uint8_t byte);

/* Do whatever is due: decode received frames and answer them, run every control tick whose time
 * has come, push queued bytes to board_link_write(). Never blocks. */
void crawler_poll(void);

/* The device time of the control tick being run (its nominal time: during a catch-up after a
 * stalled loop, earlier than board_time_us()). For boards whose servo model or sensors are
 * evaluated per tick, like the bench stand-in. */
uint32_t crawler_tick_time_us(void);

/* Microseconds until crawler_poll() has work that is not triggered by a received byte (the next
 * control tick), so a port may sleep that long or until a byte arrives. 0 = poll again now. */
uint32_t crawler_idle_us(void);

/* Counters, for ports and tests. A port may zero tick_cost_max_us to measure the next interval. */
typedef struct {
    uint32_t frames_in;       /* good frames received */
    uint32_t frames_bad;      /* bad CRC, bad COBS, too long, bad length or value */
    uint32_t framing_errors;  /* of those, not intact: bad CRC, bad COBS, too long (the COMM bit) */
    uint32_t rx_overflow;     /* bytes lost because the RX ring was full */
    uint32_t tx_dropped;      /* frames not sent because the TX ring was full */
    uint32_t ticks_late;      /* control ticks skipped because the main loop fell behind */
    uint32_t ticks;           /* control ticks run */
    uint32_t tick_cost_max_us; /* the longest control tick, on board_time_us() */
    uint32_t tick_cost_sum_us; /* … and all of them together (mean = sum / ticks) */
} crawler_stats_t;
crawler_stats_t *crawler_stats(void);

/* Device-side faults, for testing a host or a conformance suite against a firmware that is wrong
 * on purpose. Only in builds with CRAWLER_FAULTS defined (the POSIX port); zero = behave. */
#ifdef CRAWLER_FAULTS
typedef struct {
    uint32_t corrupt_every;        /* flip one bit in every Nth frame sent */
    uint32_t drop_telemetry_every; /* leave out every Nth Telemetry frame */
    int16_t no_ack_id;             /* never answer this command id (-1 = off) */
    uint32_t slow_ack_us;          /* answer acked commands this late */
    uint8_t retry_acts_twice;      /* a retried command is carried out again */
    uint8_t watchdog_late;         /* the watchdog trips at 4× its timeout */
    uint8_t no_watchdog;           /* the watchdog never trips */
    int32_t start_late_us;         /* Start commits this much after the requested time */
    float phase_error_deg;         /* servo 1 runs this far off its commanded phase */
    uint8_t ignore_limits;         /* Start never refused for travel or speed */
    uint8_t estop_one;             /* EStop unpowers servo 0 only */
    uint8_t stop_abrupt;           /* Stop halts at once instead of decaying at α */
    float telemetry_rate_error;    /* telemetry period off by this fraction (0.02 = 2 % slow) */
    uint8_t no_sample_clock;       /* SampleClock only when telemetry starts */
    uint8_t silent_unknown;        /* unknown ids and garbage get no answer */
    uint8_t odometry_backwards;    /* Odometry counts down */
    uint8_t clear_fault_ignored;   /* ClearFault is acked but nothing is cleared */
    uint8_t no_speed_clip;         /* commands clipped to the travel only, not the speed limit */
    uint8_t no_overcurrent;        /* a current above its limit is flagged, never faulted */
    uint8_t ignore_duty;           /* every wave runs at D = 0.5, whatever was staged */
    uint8_t stop_clears_latch;     /* a Stop in FAULT or ESTOP returns to IDLE */
    uint8_t slow_status;           /* Status at half the configured rate */
    uint8_t watchdog_any_range;    /* an out-of-range ConfigureWatchdog timeout Nacked as field 0, not 1 */
    uint8_t estop_exact_length;    /* an EStop with a payload is dropped (only 0 bytes e-stop) */
    uint8_t comm_fault_every;      /* a Fault COMM for every bad frame, not once as the bit is set */
    uint8_t accept_unstaged;       /* a Start of a servo with nothing staged is accepted */
    uint8_t empty_mask;            /* a Start whose mask selects no servo is accepted */
    uint8_t latched_first;         /* a latched fault is named before a bad length or field (v2's order) */
    uint8_t fault_flag_one;        /* the FAULT flag only on the servo a fault named (none if the device) */
    uint8_t running_before_commit; /* a deferred Start shows RUNNING from its Ack */
    uint8_t clock_before_ack;      /* ConfigureTelemetry sends its SampleClock(0) before the Ack */
    uint8_t hold_command;          /* a fault holds the servos at their command, not where they are */
    uint8_t no_coupling;           /* the coupling gain is taken as 0 (the phases never re-phase) */
    uint8_t read_at_ack;           /* a Start commits what was staged at its Ack, not at its time */
    uint8_t comm_on_intact;        /* an intact frame of a wrong length or value sets COMM (a framing error's bit) */
    uint8_t start_in_direct;       /* a Start in DIRECT is accepted */
    uint8_t past_start_commits;    /* a Start more than 1 s in the past commits at once */
    uint8_t limits_raised;         /* ConfigureLimits above the maxima is accepted */
    uint8_t absent_servo_limits;   /* ConfigureLimits of a servo it lacks is Acked */
    uint8_t empty_telemetry_mask;  /* telemetry with a mask selecting no servo is Acked */
    uint8_t length_detail_zero;    /* a wrong length is Nacked BAD_VALUE with detail 0, not 0xFF */
    uint8_t latched_accepts;       /* acked commands are carried out in FAULT and ESTOP */
    uint8_t watchdog_in_idle;      /* the watchdog is armed in IDLE too */
    uint8_t clear_stops_running;   /* ClearFault in RUNNING or STOPPING stops the servos */
    uint8_t setpoint_ignored;      /* a Setpoint in IDLE is ignored (never enters DIRECT) */
    uint8_t watchdog_in_latched;   /* the watchdog stays armed in FAULT and ESTOP */
    uint8_t seq_skip;              /* Telemetry.seq counts by two (2k mod 256, not the sample index) */
    uint8_t no_clock_at_start;     /* no SampleClock(0) when telemetry starts (the periodic ones stay) */
    uint8_t sync_echo_off;         /* TimeSyncResponse echoes the host's time plus 1 µs */
    float clock_rate_error;        /* the device clock runs this fraction slow (0.02 = 2 %; POSIX port) */
    uint8_t stage_starts;          /* a StageWaveform in IDLE starts its servo at once */
    uint8_t direct_stop_zero;      /* Stop in DIRECT holds 0 mm, not the last command */
    uint8_t latched_no_info;       /* GetInfo is not answered in FAULT and ESTOP */
    uint8_t watchdog_range_wide;   /* ConfigureWatchdog accepts any timeout from 1 ms */
    uint8_t limits_one_servo;      /* DeviceLimits for servo 0 only, whatever the servo count */
    uint8_t nack_unacked;          /* an unacked message of a wrong length is Nacked, not dropped */
    uint8_t bad_frame_stops;       /* a framing error stops the oscillator (as a Stop would) */
    uint8_t triangle_wave;         /* x = a·tri(θ) + o, not a·cos θ + o (same phase, same amplitude) */
} crawler_faults_t;
extern crawler_faults_t crawler_faults;
#endif

#endif /* CRAWLER_FW_H */
