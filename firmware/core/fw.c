/* The portable firmware core: framing, the state machine, acked commands, limits, the staged and
 * synchronised Start, the oscillator, Stop/EStop, the watchdog, telemetry with SampleClock,
 * Status, TimeSync, Odometry and direct setpoints. The specification is docs/protocol.md; the
 * wire format comes only from the generated crawler_protocol.h.
 *
 * Everything runs in crawler_poll(), in the main loop: received bytes are decoded and answered at
 * once, then every control tick whose time has come runs (CRAWLER_TICK_US apart, on the board's
 * microsecond clock, compared by signed differences so that its wrap is harmless).
 */
#include <string.h>

#include "crawler_board.h"
#include "crawler_fw.h"
#include "crawler_protocol.h"
#include "osc.h"

#define MAX_SERVOS CRAWLER_BOARD_MAX_SERVOS
#define ALL_SERVOS 0xFFu
#define TICKS_PER_S (1000000u / CRAWLER_TICK_US)
#define ODOMETRY_PERIOD_TICKS (10000u / CRAWLER_TICK_US) /* 100 Hz */
#define SAMPLE_CLOCK_EVERY 128u                          /* samples: well inside the 8-bit seq */
#define START_PAST_LIMIT_US 1000000                      /* a Start more than 1 s old is refused */
#define SETTLED_MM 0.001f

#ifdef CRAWLER_FAULTS
crawler_faults_t crawler_faults = {.no_ack_id = -1}; /* every other fault off */
#define FAULT(name) (crawler_faults.name)
#else
#define FAULT(name) 0
#endif

typedef struct {
    uint8_t have_wave, have_shape;
    crawler_stage_waveform_t wave;
    crawler_stage_shape_t shape;
} staged_t;

/* A lock-free single-producer single-consumer byte ring (the producer may be an interrupt). */
typedef struct {
    volatile uint32_t head; /* written by the producer only */
    volatile uint32_t tail; /* written by the consumer only */
} ring_t;

static uint8_t rx_buf[CRAWLER_RX_RING];
static ring_t rx_ring;
static uint8_t tx_buf[CRAWLER_TX_RING];
static uint32_t tx_head, tx_tail; /* indices below CRAWLER_TX_RING */

static struct {
    const crawler_board_info_t *board;
    uint8_t state;
    uint16_t faults;
    uint8_t fault_servo; /* the servo the latched fault named (0xFF: the device) */
    uint8_t capabilities;
    /* configuration (lost at a reset) */
    uint32_t watchdog_us;
    uint16_t telemetry_hz;
    uint8_t telemetry_mask;
    uint8_t status_hz;
    float travel_mm[MAX_SERVOS], current_limit_a[MAX_SERVOS], speed_mm_s[MAX_SERVOS];
    /* clocks */
    uint32_t next_tick_us, tick_us;
    uint32_t last_heartbeat_us;
    uint8_t heartbeat_seq, status_seq;
    uint32_t status_countdown, odometry_countdown;
    /* telemetry */
    uint8_t telemetry_on;
    uint32_t telemetry_every, telemetry_countdown, telemetry_phase_us;
    uint32_t sample_k, next_clock_k, telemetry_frames;
    /* servos */
    float command_mm[MAX_SERVOS], position_mm[MAX_SERVOS], current_a[MAX_SERVOS];
    float hold_mm[MAX_SERVOS], direct_mm[MAX_SERVOS];
    uint8_t limited[MAX_SERVOS], powered[MAX_SERVOS];
    osc_t osc;
    staged_t staged[MAX_SERVOS];
#ifdef CRAWLER_FAULTS
    staged_t staged_at_ack[MAX_SERVOS]; /* the read-at-ack fault commits these */
#endif
    uint8_t start_pending, start_mask;
    uint32_t start_at_us;
    /* odometry */
    float odometry_origin_mm, odometry_mm;
    /* the last acked command and its answer, for retries */
    uint8_t last_cmd[1 + CRAWLER_MAX_PAYLOAD], last_cmd_len;
    uint8_t last_reply[1 + CRAWLER_MAX_PAYLOAD], last_reply_len;
    /* the frame being received */
    uint8_t frame[CRAWLER_MAX_FRAME];
    uint8_t frame_len, frame_overlong;
    uint32_t frames_out;
#ifdef CRAWLER_FAULTS
    uint8_t delayed[1 + CRAWLER_MAX_PAYLOAD], delayed_len;
    uint32_t delayed_at_us;
#endif
} fw;

static crawler_stats_t stats;

static void bad_frame(void);

/* ------------------------------------------------------------------------------------ link */

void crawler_link_rx(uint8_t byte)
{
    uint32_t head = rx_ring.head;
    uint32_t next = (head + 1u) & (CRAWLER_RX_RING - 1u);
    if (next == rx_ring.tail) {
        ++stats.rx_overflow;
        return;
    }
    rx_buf[head] = byte;
    rx_ring.head = next;
}

static void tx_flush(void)
{
    while (tx_tail != tx_head) {
        size_t end = tx_head > tx_tail ? (size_t)tx_head : (size_t)CRAWLER_TX_RING;
        size_t n = board_link_write(tx_buf + tx_tail, end - tx_tail);
        if (n == 0) return;
        tx_tail = (uint32_t)((tx_tail + n) & (CRAWLER_TX_RING - 1u));
    }
}

/* Frame and queue one message; a frame that does not fit whole is dropped (and counted). */
static void send_raw(uint8_t id, const uint8_t *payload, size_t len)
{
    uint8_t frame[CRAWLER_MAX_FRAME + 1u];
    size_t n = crawler_serial_frame(id, payload, len, frame), free_bytes, i;
    ++fw.frames_out;
#ifdef CRAWLER_FAULTS
    if (crawler_faults.corrupt_every && fw.frames_out % crawler_faults.corrupt_every == 0) {
        frame[1] ^= (frame[1] == 0x01u) ? 0x02u : 0x01u; /* never makes a 0x00 */
    }
#endif
    free_bytes = (size_t)((tx_tail - tx_head - 1u) & (CRAWLER_TX_RING - 1u));
    if (n > free_bytes) {
        tx_flush();
        free_bytes = (size_t)((tx_tail - tx_head - 1u) & (CRAWLER_TX_RING - 1u));
        if (n > free_bytes) {
            ++stats.tx_dropped;
            return;
        }
    }
    for (i = 0; i < n; ++i) {
        tx_buf[tx_head] = frame[i];
        tx_head = (tx_head + 1u) & (CRAWLER_TX_RING - 1u);
    }
}

#define SEND(kind, ID, SIZE, msg)                         \
    do {                                                  \
        uint8_t p_[CRAWLER_MAX_PAYLOAD];                  \
        crawler_##kind##_pack(&(msg), p_);                \
        send_raw(ID, p_, SIZE);                           \
    } while (0)

static void send_fault(uint8_t code, uint8_t servo, int32_t value)
{
    crawler_fault_t m;
    m.code = code;
    m.servo = servo;
    m.value = value;
    SEND(fault, CRAWLER_ID_FAULT, CRAWLER_SIZE_FAULT, m);
}

static void send_status(void)
{
    crawler_status_t m;
    m.state = fw.state;
    if (FAULT(running_before_commit) && fw.start_pending && fw.state == CRAWLER_DEVICE_STATE_IDLE)
        m.state = CRAWLER_DEVICE_STATE_RUNNING;
    m.faults = fw.faults;
    m.bus_voltage_raw = crawler_status_bus_voltage_v_to_raw(board_bus_voltage_v());
    m.schema_hash = CRAWLER_SCHEMA_HASH;
    m.heartbeat_seq = fw.heartbeat_seq;
    fw.status_seq = (uint8_t)(fw.status_seq + 1u);
    m.seq = fw.status_seq;
    SEND(status, CRAWLER_ID_STATUS, CRAWLER_SIZE_STATUS, m);
}

/* A maximum as DeviceLimits reports it: rounded toward zero (never above what the board allows). */
static uint16_t max_raw(float value, int32_t per_unit)
{
    double q = (double)value * (double)per_unit;
    return (uint16_t)(q <= 0.0 ? 0.0 : (q >= 65535.0 ? 65535.0 : q));
}

static void send_info(void)
{
    crawler_device_info_t m;
    unsigned i;
    m.firmware_major = CRAWLER_FW_VERSION_MAJOR;
    m.firmware_minor = CRAWLER_FW_VERSION_MINOR;
    m.firmware_patch = CRAWLER_FW_VERSION_PATCH;
    m.protocol_version = CRAWLER_PROTOCOL_VERSION;
    m.schema_hash = CRAWLER_SCHEMA_HASH;
    m.servo_count = fw.board->servo_count;
    m.capabilities = fw.capabilities;
    SEND(device_info, CRAWLER_ID_DEVICE_INFO, CRAWLER_SIZE_DEVICE_INFO, m);
    {
        crawler_device_timing_t t;
        t.control_period_us = CRAWLER_TICK_US;
        SEND(device_timing, CRAWLER_ID_DEVICE_TIMING, CRAWLER_SIZE_DEVICE_TIMING, t);
    }
    for (i = 0; i < fw.board->servo_count && !(FAULT(limits_one_servo) && i > 0u); ++i) {
        crawler_device_limits_t l;
        l.servo = (uint8_t)i;
        l.travel_raw = max_raw(fw.board->max_travel_mm[i], CRAWLER_DEVICE_LIMITS_TRAVEL_MM_PER_UNIT);
        l.current_raw = max_raw(fw.board->max_current_a[i], CRAWLER_DEVICE_LIMITS_CURRENT_A_PER_UNIT);
        l.speed_raw = max_raw(fw.board->max_speed_mm_s[i], CRAWLER_DEVICE_LIMITS_SPEED_MM_S_PER_UNIT);
        SEND(device_limits, CRAWLER_ID_DEVICE_LIMITS, CRAWLER_SIZE_DEVICE_LIMITS, l);
    }
}

static void send_odometry(uint32_t time_us, float distance_mm, uint8_t event)
{
    crawler_odometry_t m;
    m.device_time_us = time_us;
    m.distance_raw = crawler_odometry_distance_mm_to_raw(FAULT(odometry_backwards) ? -distance_mm : distance_mm);
    m.event = event;
    SEND(odometry, CRAWLER_ID_ODOMETRY, CRAWLER_SIZE_ODOMETRY, m);
}

/* ------------------------------------------------------------------------------------ state */

static unsigned n_servos(void) { return fw.board->servo_count; }

static void hold_here(void)
{
    unsigned i;
    osc_reset(&fw.osc, n_servos());
    fw.start_pending = 0;
    for (i = 0; i < n_servos(); ++i) fw.hold_mm[i] = FAULT(hold_command) ? fw.command_mm[i] : fw.position_mm[i];
}

static void latch_fault(uint8_t code, uint16_t flag, uint8_t servo, int32_t value)
{
    fw.fault_servo = servo;
    fw.faults |= flag;
    fw.state = CRAWLER_DEVICE_STATE_FAULT;
    hold_here();
    send_fault(code, servo, value);
}

void crawler_init(void)
{
    unsigned i;
    const crawler_board_info_t *b = board_info();
    memset(&fw, 0, sizeof fw);
    memset(&stats, 0, sizeof stats);
    rx_ring.head = rx_ring.tail = 0;
    tx_head = tx_tail = 0;
    fw.board = b;
    fw.capabilities = (uint8_t)(CRAWLER_CAPABILITY_OSCILLATOR | CRAWLER_CAPABILITY_DIRECT_SETPOINT
                                | (b->has_current_sense ? CRAWLER_CAPABILITY_CURRENT_SENSE : 0u)
                                | (b->has_odometry ? CRAWLER_CAPABILITY_ODOMETRY : 0u)
                                | (b->has_finish_line ? CRAWLER_CAPABILITY_FINISH_LINE : 0u));
    fw.state = CRAWLER_DEVICE_STATE_BOOT;
    fw.faults = CRAWLER_FAULT_FLAGS_RESET;
    fw.watchdog_us = 500000u; /* until a ConfigureWatchdog */
    fw.telemetry_mask = ALL_SERVOS;
    fw.status_hz = 10u;
    for (i = 0; i < b->servo_count; ++i) {
        fw.travel_mm[i] = b->max_travel_mm[i];
        fw.current_limit_a[i] = b->max_current_a[i];
        fw.speed_mm_s[i] = b->max_speed_mm_s[i];
        board_servo_read(i, &fw.position_mm[i], &fw.current_a[i]);
        fw.hold_mm[i] = fw.command_mm[i] = fw.direct_mm[i] = fw.position_mm[i];
        fw.powered[i] = 1;
    }
#ifdef CRAWLER_FAULTS
    fw.delayed_len = 0;
#endif
    osc_reset(&fw.osc, b->servo_count);
    /* Ticks on whole multiples of the period, so a board whose timer interrupt marks those (the
       SysTick of ports/mps2-an385) wakes exactly when a tick is due. */
    fw.last_heartbeat_us = board_time_us();
    fw.next_tick_us = fw.last_heartbeat_us - fw.last_heartbeat_us % CRAWLER_TICK_US + CRAWLER_TICK_US;
    if (b->has_odometry) board_odometry_mm(&fw.odometry_origin_mm);
    send_fault(CRAWLER_FAULT_CODE_RESET, 0xFFu, 0);
    send_status(); /* one Status in BOOT: the first tick (within 1 ms) enters IDLE */
}

crawler_stats_t *crawler_stats(void) { return &stats; }

/* ------------------------------------------------------------------------------------ commands */

typedef struct {
    uint8_t error, detail; /* error 0 = accepted */
} verdict_t;

static const verdict_t ACCEPT = {0u, 0u};

static verdict_t refuse(uint8_t error, uint8_t detail)
{
    verdict_t v;
    v.error = error;
    v.detail = detail;
    return v;
}

static verdict_t on_limits(const crawler_configure_limits_t *m)
{
    const crawler_board_info_t *b = fw.board;
    float travel = crawler_configure_limits_travel_mm_from_raw(m->travel_raw);
    float current = crawler_configure_limits_current_a_from_raw(m->current_raw);
    float speed = crawler_configure_limits_speed_mm_s_from_raw(m->speed_raw);
    if (m->servo >= n_servos()) return FAULT(absent_servo_limits) ? ACCEPT : refuse(CRAWLER_NACK_CODE_BAD_SERVO, m->servo);
    /* raw against the reported raw maxima: what DeviceLimits said is always accepted */
    if (!FAULT(limits_raised) && (m->travel_raw > max_raw(b->max_travel_mm[m->servo], CRAWLER_DEVICE_LIMITS_TRAVEL_MM_PER_UNIT)
        || m->current_raw > max_raw(b->max_current_a[m->servo], CRAWLER_DEVICE_LIMITS_CURRENT_A_PER_UNIT)
        || m->speed_raw > max_raw(b->max_speed_mm_s[m->servo], CRAWLER_DEVICE_LIMITS_SPEED_MM_S_PER_UNIT)))
        return refuse(CRAWLER_NACK_CODE_LIMIT, m->servo);
    fw.travel_mm[m->servo] = travel;
    fw.current_limit_a[m->servo] = current;
    fw.speed_mm_s[m->servo] = speed;
    return ACCEPT;
}

static verdict_t on_telemetry_cfg(const crawler_configure_telemetry_t *m)
{
    if (m->rate_hz && !(m->servo_mask & ((1u << n_servos()) - 1u)) && !FAULT(empty_telemetry_mask))
        return refuse(CRAWLER_NACK_CODE_BAD_SERVO, 0xFFu);
    if (m->rate_hz && TICKS_PER_S % m->rate_hz) return refuse(CRAWLER_NACK_CODE_BAD_VALUE, 1u);
    fw.telemetry_hz = m->rate_hz;
    fw.telemetry_mask = m->servo_mask;
    fw.status_hz = m->status_rate_hz;
    fw.status_countdown = 1u;
    fw.telemetry_on = m->rate_hz != 0u;
    fw.telemetry_every = m->rate_hz ? TICKS_PER_S / m->rate_hz : 0u;
    fw.telemetry_countdown = 1u; /* the first sample is the next tick */
    fw.sample_k = 0u;
    fw.next_clock_k = 0u;
    fw.telemetry_phase_us = 0u;
    if (FAULT(clock_before_ack) && m->rate_hz) {
        crawler_sample_clock_t c;
        c.sample_index = 0u;
        c.device_time_us = fw.next_tick_us;
        SEND(sample_clock, CRAWLER_ID_SAMPLE_CLOCK, CRAWLER_SIZE_SAMPLE_CLOCK, c);
    }
    return ACCEPT;
}

static verdict_t on_watchdog(const crawler_configure_watchdog_t *m)
{
    fw.watchdog_us = (uint32_t)m->timeout_ms * 1000u;
    fw.last_heartbeat_us = board_time_us();
    return ACCEPT;
}

static verdict_t on_clear_fault(void)
{
    unsigned s;
    if (FAULT(clear_fault_ignored)) return ACCEPT;
    for (s = 0; s < n_servos(); ++s) {
        float c = fw.current_a[s] < 0.0f ? -fw.current_a[s] : fw.current_a[s];
        if (c > fw.current_limit_a[s]) return refuse(CRAWLER_NACK_CODE_FAULT_LATCHED, CRAWLER_FAULT_CODE_OVERCURRENT);
    }
    fw.faults = 0u;
    if (FAULT(clear_stops_running)
        && (fw.state == CRAWLER_DEVICE_STATE_RUNNING || fw.state == CRAWLER_DEVICE_STATE_STOPPING)) {
        hold_here();
        fw.state = CRAWLER_DEVICE_STATE_IDLE;
    }
    if (fw.state == CRAWLER_DEVICE_STATE_FAULT || fw.state == CRAWLER_DEVICE_STATE_ESTOP) {
        unsigned i;
        for (i = 0; i < n_servos(); ++i) {
            fw.hold_mm[i] = fw.position_mm[i]; /* where they are now */
            if (fw.state == CRAWLER_DEVICE_STATE_ESTOP) fw.command_mm[i] = fw.position_mm[i]; /* no move back */
            fw.powered[i] = 1;
        }
        fw.state = CRAWLER_DEVICE_STATE_IDLE;
    }
    fw.last_heartbeat_us = board_time_us();
    return ACCEPT;
}

static verdict_t on_start(const crawler_start_t *m, uint32_t now_us)
{
    unsigned i;
    /* in the spec's order: the servos, the state, what is staged, the limits, the time */
    if (!(m->servo_mask & ((1u << n_servos()) - 1u)) && !FAULT(empty_mask))
        return refuse(CRAWLER_NACK_CODE_BAD_SERVO, 0xFFu);
    if (fw.state == CRAWLER_DEVICE_STATE_DIRECT && !FAULT(start_in_direct))
        return refuse(CRAWLER_NACK_CODE_BAD_STATE, fw.state);
    for (i = 0; i < n_servos() && !FAULT(accept_unstaged); ++i)
        if ((m->servo_mask & (1u << i)) && (!fw.staged[i].have_wave || !fw.staged[i].have_shape))
            return refuse(CRAWLER_NACK_CODE_BAD_VALUE, (uint8_t)i);
    for (i = 0; i < n_servos(); ++i) {
        const staged_t *st = &fw.staged[i];
        float a, d, o, peak;
        if (!(m->servo_mask & (1u << i)) || !st->have_wave || !st->have_shape) continue;
        a = crawler_stage_waveform_amplitude_mm_from_raw(st->wave.amplitude_raw);
        d = crawler_stage_shape_duty_from_raw(st->shape.duty_raw);
        o = crawler_stage_shape_offset_mm_from_raw(st->shape.offset_raw);
        peak = 2.0f * 3.14159265f * crawler_stage_waveform_frequency_hz_from_raw(st->wave.frequency_raw) * a
               / (2.0f * (d < 1.0f - d ? d : 1.0f - d));
        if (FAULT(ignore_limits)) continue;
        if ((o < 0.0f ? -o : o) + a > fw.travel_mm[i] + 1e-4f || peak > fw.speed_mm_s[i] + 1e-3f)
            return refuse(CRAWLER_NACK_CODE_LIMIT, (uint8_t)i);
    }
    if (m->start_time_us != 0u && (int32_t)(m->start_time_us - now_us) < -START_PAST_LIMIT_US
        && !FAULT(past_start_commits))
        return refuse(CRAWLER_NACK_CODE_TIME_PAST, 0u);
    fw.start_pending = 1;
    fw.start_mask = m->servo_mask;
#ifdef CRAWLER_FAULTS
    memcpy(fw.staged_at_ack, fw.staged, sizeof fw.staged);
#endif
    fw.start_at_us = m->start_time_us ? m->start_time_us : now_us;
#ifdef CRAWLER_FAULTS
    fw.start_at_us += (uint32_t)crawler_faults.start_late_us;
#endif
    return ACCEPT;
}

/* the stage-starts fault: a servo staged whole in IDLE starts at the next tick, as on a Start */
static void stage_starts(uint8_t servo)
{
    if (!FAULT(stage_starts) || fw.state != CRAWLER_DEVICE_STATE_IDLE) return;
    if (!fw.staged[servo].have_wave || !fw.staged[servo].have_shape) return;
    fw.start_pending = 1;
    fw.start_mask = (uint8_t)(fw.start_mask | (1u << servo));
    fw.start_at_us = board_time_us();
}

static verdict_t on_stage_wave(const crawler_stage_waveform_t *m)
{
    if (m->servo >= n_servos()) return refuse(CRAWLER_NACK_CODE_BAD_SERVO, m->servo);
    fw.staged[m->servo].wave = *m;
    fw.staged[m->servo].have_wave = 1;
    stage_starts(m->servo);
    return ACCEPT;
}

static verdict_t on_stage_shape(const crawler_stage_shape_t *m)
{
    if (m->servo >= n_servos()) return refuse(CRAWLER_NACK_CODE_BAD_SERVO, m->servo);
    fw.staged[m->servo].shape = *m;
    fw.staged[m->servo].have_shape = 1;
    stage_starts(m->servo);
    return ACCEPT;
}

static void on_stop(const crawler_stop_t *m)
{
    unsigned i;
    (void)m;
    fw.start_pending = 0;
    if (fw.state == CRAWLER_DEVICE_STATE_RUNNING) {
        for (i = 0; i < n_servos(); ++i) {
            osc_stop(&fw.osc, i);
            if (FAULT(stop_abrupt)) fw.osc.servo[i].amplitude_mm = 0.0f;
        }
        fw.state = CRAWLER_DEVICE_STATE_STOPPING;
    } else if (fw.state == CRAWLER_DEVICE_STATE_DIRECT) {
        /* the last command, after the limits: a speed-clipped move stops where it is */
        for (i = 0; i < n_servos(); ++i) fw.hold_mm[i] = FAULT(direct_stop_zero) ? 0.0f : fw.command_mm[i];
        fw.state = CRAWLER_DEVICE_STATE_IDLE;
    } else if (FAULT(stop_clears_latch)
               && (fw.state == CRAWLER_DEVICE_STATE_FAULT || fw.state == CRAWLER_DEVICE_STATE_ESTOP)) {
        fw.state = CRAWLER_DEVICE_STATE_IDLE;
    }
}

static void on_estop(void)
{
    unsigned i;
    if (fw.state != CRAWLER_DEVICE_STATE_ESTOP) send_fault(CRAWLER_FAULT_CODE_ESTOP, 0xFFu, 0);
    fw.faults |= CRAWLER_FAULT_FLAGS_ESTOP;
    fw.state = CRAWLER_DEVICE_STATE_ESTOP;
    hold_here();
    for (i = 0; i < n_servos(); ++i) {
        fw.powered[i] = (uint8_t)(FAULT(estop_one) && i != 0u);
        if (!fw.powered[i]) fw.command_mm[i] = fw.position_mm[i]; /* frozen where it was measured */
    }
    /* unpowered now, not at the next tick */
    for (i = 0; i < n_servos(); ++i) board_servo_command(i, fw.position_mm[i], fw.powered[i]);
}

static void on_setpoint(const crawler_setpoint_t *m)
{
    unsigned i;
    if (m->servo >= n_servos() || FAULT(setpoint_ignored)) return;
    if (fw.state == CRAWLER_DEVICE_STATE_IDLE) {
        for (i = 0; i < n_servos(); ++i) fw.direct_mm[i] = fw.hold_mm[i];
        fw.state = CRAWLER_DEVICE_STATE_DIRECT;
        fw.start_pending = 0; /* a Start never commits in DIRECT */
        fw.last_heartbeat_us = board_time_us(); /* entering DIRECT restarts the watchdog window */
    }
    if (fw.state == CRAWLER_DEVICE_STATE_DIRECT) fw.direct_mm[m->servo] = crawler_setpoint_position_mm_from_raw(m->position_raw);
}

static void send_answer(uint8_t id, uint8_t seq, verdict_t v, uint32_t now_us)
{
    uint8_t payload[CRAWLER_MAX_PAYLOAD];
    uint8_t reply_id;
    size_t size;
    if (v.error == 0u) {
        crawler_ack_t a;
        a.command_id = id;
        a.seq = seq;
        crawler_ack_pack(&a, payload);
        reply_id = CRAWLER_ID_ACK;
        size = CRAWLER_SIZE_ACK;
    } else {
        crawler_nack_t n;
        n.command_id = id;
        n.seq = seq;
        n.error = v.error;
        n.detail = v.detail;
        crawler_nack_pack(&n, payload);
        reply_id = CRAWLER_ID_NACK;
        size = CRAWLER_SIZE_NACK;
    }
    fw.last_reply[0] = reply_id;
    memcpy(fw.last_reply + 1, payload, size);
    fw.last_reply_len = (uint8_t)(size + 1u);
#ifdef CRAWLER_FAULTS
    if (crawler_faults.slow_ack_us) {
        memcpy(fw.delayed, fw.last_reply, fw.last_reply_len);
        fw.delayed_len = fw.last_reply_len;
        fw.delayed_at_us = now_us + crawler_faults.slow_ack_us;
        return;
    }
#endif
    (void)now_us;
    send_raw(reply_id, payload, size);
}

/* The first invalid field of an acked command (the header's check functions): CRAWLER_CHECK_OK,
   CRAWLER_CHECK_LENGTH, or the field's index, which Nack BAD_VALUE carries as its detail. */
static int check_payload(uint8_t id, const uint8_t *payload, int len)
{
    size_t n = (size_t)len;
    switch (id) {
    case CRAWLER_ID_CLEAR_FAULT: return crawler_clear_fault_check(payload, n);
    case CRAWLER_ID_CONFIGURE_LIMITS: return crawler_configure_limits_check(payload, n);
    case CRAWLER_ID_CONFIGURE_TELEMETRY: return crawler_configure_telemetry_check(payload, n);
    case CRAWLER_ID_CONFIGURE_WATCHDOG: {
        int bad = crawler_configure_watchdog_check(payload, n);
        /* a firmware that names the wrong field (0, not 1) for an out-of-range timeout */
        if (FAULT(watchdog_any_range) && bad == 1) return 0;
        if (FAULT(watchdog_range_wide) && bad == 1 && n == CRAWLER_SIZE_CONFIGURE_WATCHDOG) return CRAWLER_CHECK_OK;
        return bad;
    }
    case CRAWLER_ID_STAGE_WAVEFORM: return crawler_stage_waveform_check(payload, n);
    case CRAWLER_ID_STAGE_SHAPE: return crawler_stage_shape_check(payload, n);
    case CRAWLER_ID_START: return crawler_start_check(payload, n);
    case CRAWLER_ID_RESET_PLANT: return crawler_reset_plant_check(payload, n);
    default: return CRAWLER_CHECK_OK;
    }
}

static uint8_t latched_code(void)
{
    /* the FaultCode of the one latched fault (RESET and COMM are informational), 0 if several */
    static const struct { uint16_t flag; uint8_t code; } MAP[] = {
        {CRAWLER_FAULT_FLAGS_WATCHDOG, CRAWLER_FAULT_CODE_WATCHDOG},
        {CRAWLER_FAULT_FLAGS_OVERCURRENT, CRAWLER_FAULT_CODE_OVERCURRENT},
        {CRAWLER_FAULT_FLAGS_TRAVEL_LIMIT, CRAWLER_FAULT_CODE_TRAVEL_LIMIT},
        {CRAWLER_FAULT_FLAGS_UNDERVOLTAGE, CRAWLER_FAULT_CODE_UNDERVOLTAGE},
        {CRAWLER_FAULT_FLAGS_OVERVOLTAGE, CRAWLER_FAULT_CODE_OVERVOLTAGE},
        {CRAWLER_FAULT_FLAGS_STALL, CRAWLER_FAULT_CODE_STALL},
        {CRAWLER_FAULT_FLAGS_ESTOP, CRAWLER_FAULT_CODE_ESTOP},
        {CRAWLER_FAULT_FLAGS_INTERNAL, CRAWLER_FAULT_CODE_INTERNAL},
    };
    size_t i;
    uint8_t code = 0u;
    for (i = 0; i < sizeof MAP / sizeof MAP[0]; ++i) {
        if (!(fw.faults & MAP[i].flag)) continue;
        if (code) return 0u;
        code = MAP[i].code;
    }
    return code;
}

/* An acked command, judged in the spec's order of refusals: a retry of the last one is answered
   again without acting twice; then its length and fields; then BOOT and a latched fault; then the
   command's own rules. */
static void handle_acked(uint8_t id, const uint8_t *payload, int len, uint32_t now_us)
{
    verdict_t v = ACCEPT;
    int bad;
    uint8_t seq = len > 0 ? payload[0] : 0u;
#ifdef CRAWLER_FAULTS
    if (crawler_faults.no_ack_id == (int16_t)id) return;
#endif
    if (fw.last_reply_len && fw.last_cmd_len == (uint8_t)(len + 1) && fw.last_cmd[0] == id
        && memcmp(fw.last_cmd + 1, payload, (size_t)len) == 0 && !FAULT(retry_acts_twice)) {
        send_raw(fw.last_reply[0], fw.last_reply + 1, (size_t)fw.last_reply_len - 1u);
        return;
    }
    bad = check_payload(id, payload, len);
    if (FAULT(latched_first) && (fw.state == CRAWLER_DEVICE_STATE_FAULT || fw.state == CRAWLER_DEVICE_STATE_ESTOP)
        && id != CRAWLER_ID_CLEAR_FAULT)
        bad = CRAWLER_CHECK_OK; /* v2's order: the latch first */
    if (bad == CRAWLER_CHECK_LENGTH && FAULT(length_detail_zero)) bad = 0;
    if (bad != CRAWLER_CHECK_OK) {
        v = refuse(CRAWLER_NACK_CODE_BAD_VALUE, (uint8_t)bad);
        if (FAULT(comm_on_intact)) bad_frame();
    } else if (fw.state == CRAWLER_DEVICE_STATE_BOOT) {
        v = refuse(CRAWLER_NACK_CODE_BAD_STATE, CRAWLER_DEVICE_STATE_BOOT);
    } else if (fw.state == CRAWLER_DEVICE_STATE_FAULT || fw.state == CRAWLER_DEVICE_STATE_ESTOP) {
        if (id != CRAWLER_ID_CLEAR_FAULT && !FAULT(latched_accepts)) v = refuse(CRAWLER_NACK_CODE_FAULT_LATCHED, latched_code());
    }
    if (v.error == 0u) { /* (each unpack succeeds: the payload was checked) */
        switch (id) {
        case CRAWLER_ID_CLEAR_FAULT: {
            crawler_clear_fault_t m;
            if (crawler_clear_fault_unpack(&m, payload, (size_t)len) == 0) v = on_clear_fault();
            break;
        }
        case CRAWLER_ID_CONFIGURE_LIMITS: {
            crawler_configure_limits_t m;
            if (crawler_configure_limits_unpack(&m, payload, (size_t)len) == 0) v = on_limits(&m);
            break;
        }
        case CRAWLER_ID_CONFIGURE_TELEMETRY: {
            crawler_configure_telemetry_t m;
            if (crawler_configure_telemetry_unpack(&m, payload, (size_t)len) == 0) v = on_telemetry_cfg(&m);
            break;
        }
        case CRAWLER_ID_CONFIGURE_WATCHDOG: {
            crawler_configure_watchdog_t m;
            if (crawler_configure_watchdog_unpack(&m, payload, (size_t)len) == 0) v = on_watchdog(&m);
            break;
        }
        case CRAWLER_ID_STAGE_WAVEFORM: {
            crawler_stage_waveform_t m;
            if (crawler_stage_waveform_unpack(&m, payload, (size_t)len) == 0) v = on_stage_wave(&m);
            break;
        }
        case CRAWLER_ID_STAGE_SHAPE: {
            crawler_stage_shape_t m;
            if (crawler_stage_shape_unpack(&m, payload, (size_t)len) == 0) v = on_stage_shape(&m);
            break;
        }
        case CRAWLER_ID_START: {
            crawler_start_t m;
            if (crawler_start_unpack(&m, payload, (size_t)len) == 0) v = on_start(&m, now_us);
            break;
        }
        case CRAWLER_ID_RESET_PLANT: {
            crawler_reset_plant_t m;
            if (crawler_reset_plant_unpack(&m, payload, (size_t)len) == 0) v = refuse(CRAWLER_NACK_CODE_UNSUPPORTED, 6u); /* Capability PLANT_RESET is bit 6 */
            break;
        }
        default:
            break;
        }
    }
    fw.last_cmd[0] = id;
    memcpy(fw.last_cmd + 1, payload, (size_t)len);
    fw.last_cmd_len = (uint8_t)(len + 1);
    send_answer(id, seq, v, now_us);
}

static int is_acked(uint8_t id)
{
    switch (id) {
    case CRAWLER_ID_CLEAR_FAULT:
    case CRAWLER_ID_CONFIGURE_LIMITS:
    case CRAWLER_ID_CONFIGURE_TELEMETRY:
    case CRAWLER_ID_CONFIGURE_WATCHDOG:
    case CRAWLER_ID_STAGE_WAVEFORM:
    case CRAWLER_ID_STAGE_SHAPE:
    case CRAWLER_ID_START:
    case CRAWLER_ID_RESET_PLANT:
        return 1;
    default:
        return 0;
    }
}

static void handle_message(uint8_t id, const uint8_t *payload, int len)
{
    uint32_t now_us = board_time_us();
    ++stats.frames_in;
    if (is_acked(id)) {
        handle_acked(id, payload, len, now_us);
        return;
    }
    switch (id) {
    case CRAWLER_ID_E_STOP: /* any intact frame of id 0x00 is an EStop, whatever its length */
        if (FAULT(estop_exact_length) && len != 0) break;
        on_estop();
        return;
    case CRAWLER_ID_STOP: {
        crawler_stop_t m;
        if (crawler_stop_unpack(&m, payload, (size_t)len)) break;
        on_stop(&m);
        return;
    }
    case CRAWLER_ID_HEARTBEAT: {
        crawler_heartbeat_t m;
        if (crawler_heartbeat_unpack(&m, payload, (size_t)len)) break;
        fw.last_heartbeat_us = now_us;
        fw.heartbeat_seq = m.seq;
        return;
    }
    case CRAWLER_ID_SETPOINT: {
        crawler_setpoint_t m;
        if (crawler_setpoint_unpack(&m, payload, (size_t)len)) break;
        on_setpoint(&m);
        return;
    }
    case CRAWLER_ID_TIME_SYNC_REQUEST: {
        crawler_time_sync_request_t m;
        crawler_time_sync_response_t r;
        if (crawler_time_sync_request_unpack(&m, payload, (size_t)len)) break;
        r.host_time_us = FAULT(sync_echo_off) ? m.host_time_us + 1u : m.host_time_us;
        r.device_time_us = now_us;
        SEND(time_sync_response, CRAWLER_ID_TIME_SYNC_RESPONSE, CRAWLER_SIZE_TIME_SYNC_RESPONSE, r);
        return;
    }
    case CRAWLER_ID_GET_INFO: {
        crawler_get_info_t m;
        if (crawler_get_info_unpack(&m, payload, (size_t)len)) break;
        if (FAULT(latched_no_info)
            && (fw.state == CRAWLER_DEVICE_STATE_FAULT || fw.state == CRAWLER_DEVICE_STATE_ESTOP))
            return;
        send_info();
        return;
    }
    default: {
        /* an id that is not a host → device message: refused, whatever it was. An id above 0x7F
           cannot be named in a Nack (command_id is 7 bits): it is named by its low 7 bits, as the
           host's reference device (firmware_protocol.refusal_for) does. */
        verdict_t v = refuse(CRAWLER_NACK_CODE_UNKNOWN_COMMAND, 0u);
        if (FAULT(silent_unknown)) return;
        send_answer((uint8_t)(id & 0x7Fu), len > 0 ? payload[0] : 0u, v, now_us);
        fw.last_reply_len = 0; /* not a command a retry could repeat */
        return;
    }
    }
    ++stats.frames_bad; /* an unacked message with a bad length or value: dropped */
    --stats.frames_in;
    if (FAULT(nack_unacked)) send_answer(id, len > 0 ? payload[0] : 0u, refuse(CRAWLER_NACK_CODE_BAD_VALUE, 0xFFu), now_us);
}

static void bad_frame(void)
{
    ++stats.frames_bad;
    ++stats.framing_errors;
    /* informational: nothing stops. One Fault COMM as the bit is set, not one per bad frame. */
    if (!(fw.faults & CRAWLER_FAULT_FLAGS_COMM) || FAULT(comm_fault_every)) send_fault(CRAWLER_FAULT_CODE_COMM, 0xFFu, (int32_t)stats.framing_errors);
    fw.faults |= CRAWLER_FAULT_FLAGS_COMM;
    if (FAULT(bad_frame_stops)) {
        crawler_stop_t stop;
        stop.servo_mask = ALL_SERVOS;
        on_stop(&stop);
    }
}

static void receive(void)
{
    while (rx_ring.tail != rx_ring.head) {
        uint32_t tail = rx_ring.tail;
        uint8_t byte = rx_buf[tail];
        rx_ring.tail = (tail + 1u) & (CRAWLER_RX_RING - 1u);
        if (byte != 0u) {
            if (fw.frame_len < CRAWLER_MAX_FRAME) fw.frame[fw.frame_len++] = byte;
            else fw.frame_overlong = 1;
            continue;
        }
        if (fw.frame_overlong) {
            bad_frame();
        } else if (fw.frame_len) {
            uint8_t id, payload[CRAWLER_MAX_PAYLOAD + 3u];
            int n = crawler_serial_unframe(fw.frame, fw.frame_len, &id, payload);
            if (n < 0 || n > (int)CRAWLER_MAX_PAYLOAD) bad_frame();
            else handle_message(id, payload, n);
        }
        fw.frame_len = 0;
        fw.frame_overlong = 0;
    }
}

/* ------------------------------------------------------------------------------------ the tick */

static void commit_start(uint32_t tick_us)
{
    unsigned i;
    /* A timely Start falls between two ticks: the phase is advanced by that fraction, so the wave
       is the one that started at start_time_us. One that came late commits now, at φ = p. */
    uint32_t late_us = tick_us - fw.start_at_us;
    if (late_us >= CRAWLER_TICK_US) late_us = 0u;
    int from_rest = fw.state != CRAWLER_DEVICE_STATE_RUNNING && fw.state != CRAWLER_DEVICE_STATE_STOPPING;
    fw.start_pending = 0;
    if (from_rest) osc_reset(&fw.osc, n_servos());
    for (i = 0; i < n_servos(); ++i) {
        const staged_t *st = &fw.staged[i];
        osc_wave_t w;
#ifdef CRAWLER_FAULTS
        if (crawler_faults.read_at_ack) st = &fw.staged_at_ack[i];
#endif
        if (!(fw.start_mask & (1u << i)) || !st->have_wave || !st->have_shape) continue;
        w.amplitude_raw = st->wave.amplitude_raw;
        w.frequency_raw = st->wave.frequency_raw;
        w.phase_raw = st->wave.phase_raw;
        w.offset_raw = st->shape.offset_raw;
        w.duty_raw = FAULT(ignore_duty) ? (uint8_t)125u : st->shape.duty_raw; /* 125 × 0.004 = 0.5 */
        w.coupling_raw = FAULT(no_coupling) ? (uint16_t)0u : st->shape.coupling_raw;
        w.alpha_raw = st->shape.alpha_raw;
        osc_adopt(&fw.osc, i, &w, CRAWLER_TICK_US);
#ifdef CRAWLER_FAULTS
        if (i == 1u && crawler_faults.phase_error_deg != 0.0f) /* the coupling then holds it there */
            fw.osc.servo[i].target_phase += (uint32_t)(int32_t)(crawler_faults.phase_error_deg / 360.0f * 4294967296.0f);
#endif
        if (from_rest) osc_start(&fw.osc, i, fw.position_mm[i], late_us, CRAWLER_TICK_US);
    }
    if (from_rest) fw.last_heartbeat_us = tick_us; /* entering RUNNING restarts the watchdog window */
    if (from_rest && fw.board->has_odometry) {
        board_odometry_mm(&fw.odometry_origin_mm);
        fw.odometry_mm = 0.0f;
    }
    fw.state = CRAWLER_DEVICE_STATE_RUNNING;
}

static uint8_t servo_flags(unsigned i)
{
    uint8_t f = 0u;
    if (fw.powered[i]) f |= CRAWLER_SERVO_FLAGS_ENABLED;
    if (fw.state == CRAWLER_DEVICE_STATE_RUNNING || fw.state == CRAWLER_DEVICE_STATE_STOPPING)
        if (fw.osc.servo[i].running) f |= CRAWLER_SERVO_FLAGS_OSCILLATING;
    if (fw.state == CRAWLER_DEVICE_STATE_DIRECT) f |= CRAWLER_SERVO_FLAGS_DIRECT;
    if (fw.limited[i]) f |= CRAWLER_SERVO_FLAGS_LIMITED;
    if (fw.current_a[i] > fw.current_limit_a[i] || -fw.current_a[i] > fw.current_limit_a[i])
        f |= CRAWLER_SERVO_FLAGS_OVERCURRENT;
    if (fw.state == CRAWLER_DEVICE_STATE_FAULT && (!FAULT(fault_flag_one) || fw.fault_servo == i))
        f |= CRAWLER_SERVO_FLAGS_FAULT;
    return f;
}

static void sample(uint32_t tick_us)
{
    unsigned i;
    if (fw.sample_k == 0u || (fw.sample_k >= fw.next_clock_k && !FAULT(no_sample_clock))) {
        crawler_sample_clock_t c;
        uint32_t every = fw.telemetry_hz < SAMPLE_CLOCK_EVERY ? fw.telemetry_hz : SAMPLE_CLOCK_EVERY;
        c.sample_index = fw.sample_k;
        c.device_time_us = tick_us;
        if (!(FAULT(no_clock_at_start) && fw.sample_k == 0u))
            SEND(sample_clock, CRAWLER_ID_SAMPLE_CLOCK, CRAWLER_SIZE_SAMPLE_CLOCK, c);
        fw.next_clock_k = fw.sample_k + (every ? every : 1u);
    }
    for (i = 0; i < n_servos(); ++i) {
        crawler_telemetry_t t;
        if (!(fw.telemetry_mask & (1u << i))) continue;
        ++fw.telemetry_frames;
#ifdef CRAWLER_FAULTS
        if (crawler_faults.drop_telemetry_every && fw.telemetry_frames % crawler_faults.drop_telemetry_every == 0)
            continue;
#endif
        t.seq = (uint8_t)(FAULT(seq_skip) ? 2u * fw.sample_k : fw.sample_k);
        t.servo = (uint8_t)i;
        t.flags = servo_flags(i);
        t.position_raw = crawler_telemetry_position_mm_to_raw(fw.position_mm[i]);
        t.command_raw = crawler_telemetry_command_mm_to_raw(fw.command_mm[i]);
        t.current_raw = crawler_telemetry_current_a_to_raw(fw.current_a[i]);
        SEND(telemetry, CRAWLER_ID_TELEMETRY, CRAWLER_SIZE_TELEMETRY, t);
    }
    ++fw.sample_k;
}

static void control_tick(uint32_t tick_us)
{
    unsigned i;
    uint8_t st;
    float dt_s = (float)CRAWLER_TICK_US * 1e-6f;
    if (fw.state == CRAWLER_DEVICE_STATE_BOOT) fw.state = CRAWLER_DEVICE_STATE_IDLE;
    if (fw.state == CRAWLER_DEVICE_STATE_RUNNING || fw.state == CRAWLER_DEVICE_STATE_STOPPING) osc_step(&fw.osc);
    if (fw.start_pending && (int32_t)(tick_us - fw.start_at_us) >= 0) commit_start(tick_us);
    st = fw.state;
    for (i = 0; i < n_servos(); ++i) {
        float want, step_max = fw.speed_mm_s[i] * dt_s, prev = fw.command_mm[i];
        if (st == CRAWLER_DEVICE_STATE_RUNNING || st == CRAWLER_DEVICE_STATE_STOPPING) {
            want = fw.osc.servo[i].running ? osc_position_mm(&fw.osc, i) : fw.hold_mm[i];
#ifdef CRAWLER_FAULTS
            if (FAULT(triangle_wave) && fw.osc.servo[i].running) {
                const osc_servo_t *o = &fw.osc.servo[i];
                float u = (float)o->phase * (1.0f / 4294967296.0f); /* in turns: cos θ = 1 at 0 */
                want = o->amplitude_mm * (1.0f - 4.0f * (u < 0.5f ? u : 1.0f - u)) + o->offset_mm;
            }
#endif
        } else if (st == CRAWLER_DEVICE_STATE_DIRECT)
            want = fw.direct_mm[i];
        else if (st == CRAWLER_DEVICE_STATE_ESTOP && !fw.powered[i])
            want = prev; /* unpowered: the command stays where the EStop measured it */
        else
            want = fw.hold_mm[i];
        fw.limited[i] = 0;
        if (want > fw.travel_mm[i]) want = fw.travel_mm[i], fw.limited[i] = 1;
        if (want < -fw.travel_mm[i]) want = -fw.travel_mm[i], fw.limited[i] = 1;
        if (FAULT(no_speed_clip)) step_max = 1e9f;
        if (want > prev + step_max) want = prev + step_max, fw.limited[i] = 1;
        if (want < prev - step_max) want = prev - step_max, fw.limited[i] = 1;
        fw.command_mm[i] = want;
        board_servo_command(i, want, fw.powered[i]);
    }
    for (i = 0; i < n_servos(); ++i) board_servo_read(i, &fw.position_mm[i], &fw.current_a[i]);
    /* over-current: a latched fault, the servos holding where they are */
    for (i = 0; i < n_servos(); ++i) {
        float c = fw.current_a[i] < 0.0f ? -fw.current_a[i] : fw.current_a[i];
        if (c > fw.current_limit_a[i] && fw.state != CRAWLER_DEVICE_STATE_FAULT
            && fw.state != CRAWLER_DEVICE_STATE_ESTOP && !FAULT(no_overcurrent))
            latch_fault(CRAWLER_FAULT_CODE_OVERCURRENT, CRAWLER_FAULT_FLAGS_OVERCURRENT, (uint8_t)i,
                        (int32_t)(c * 1000.0f + 0.5f));
    }
    /* the watchdog: while anything moves */
    if ((fw.state == CRAWLER_DEVICE_STATE_RUNNING || fw.state == CRAWLER_DEVICE_STATE_STOPPING
         || fw.state == CRAWLER_DEVICE_STATE_DIRECT
         || (FAULT(watchdog_in_idle) && fw.state == CRAWLER_DEVICE_STATE_IDLE)
         || (FAULT(watchdog_in_latched)
             && (fw.state == CRAWLER_DEVICE_STATE_FAULT || fw.state == CRAWLER_DEVICE_STATE_ESTOP)))
        && !FAULT(no_watchdog)) {
        uint32_t gap = tick_us - fw.last_heartbeat_us;
        uint32_t limit = FAULT(watchdog_late) ? 4u * fw.watchdog_us : fw.watchdog_us;
        if ((int32_t)gap > (int32_t)limit)
            latch_fault(CRAWLER_FAULT_CODE_WATCHDOG, CRAWLER_FAULT_FLAGS_WATCHDOG, 0xFFu, (int32_t)(gap / 1000u));
    }
    if (fw.state == CRAWLER_DEVICE_STATE_STOPPING && osc_settled(&fw.osc)) {
        for (i = 0; i < n_servos(); ++i) fw.hold_mm[i] = fw.command_mm[i];
        osc_reset(&fw.osc, n_servos());
        fw.state = CRAWLER_DEVICE_STATE_IDLE;
    }
    /* telemetry, on its sample clock */
    if (fw.telemetry_on && --fw.telemetry_countdown == 0u) {
        fw.telemetry_countdown = fw.telemetry_every;
#ifdef CRAWLER_FAULTS
        if (crawler_faults.telemetry_rate_error != 0.0f) {
            /* a clock running off: every so often a sample comes one tick late */
            fw.telemetry_phase_us += (uint32_t)(crawler_faults.telemetry_rate_error * 1e6f);
            if (fw.telemetry_phase_us >= 1000000u) {
                fw.telemetry_phase_us -= 1000000u;
                fw.telemetry_countdown += 1u;
            }
        }
#endif
        sample(tick_us);
    }
    /* odometry and the finish line */
    if (fw.board->has_odometry) {
        float d;
        if (board_odometry_mm(&d)) fw.odometry_mm = d - fw.odometry_origin_mm;
        if (--fw.odometry_countdown == 0u || fw.odometry_countdown > ODOMETRY_PERIOD_TICKS) {
            fw.odometry_countdown = ODOMETRY_PERIOD_TICKS;
            send_odometry(tick_us, fw.odometry_mm, CRAWLER_ODOMETRY_EVENT_PERIODIC);
        }
    }
    if (fw.board->has_finish_line) {
        uint32_t at;
        if (board_finish_line(&at)) send_odometry(at, fw.odometry_mm, CRAWLER_ODOMETRY_EVENT_FINISH_LINE);
    }
    if (--fw.status_countdown == 0u || fw.status_countdown > TICKS_PER_S) {
        fw.status_countdown = (TICKS_PER_S + fw.status_hz / 2u) / (fw.status_hz ? fw.status_hz : 1u);
        if (FAULT(slow_status)) fw.status_countdown *= 2u;
        send_status();
    }
}

void crawler_poll(void)
{
    uint32_t now_us, behind;
    /* In BOOT, once the first tick is due, run it (it enters IDLE) before reading commands. */
    if (fw.state != CRAWLER_DEVICE_STATE_BOOT || (int32_t)(board_time_us() - fw.next_tick_us) < 0) receive();
#ifdef CRAWLER_FAULTS
    if (fw.delayed_len && (int32_t)(board_time_us() - fw.delayed_at_us) >= 0) {
        send_raw(fw.delayed[0], fw.delayed + 1, (size_t)fw.delayed_len - 1u);
        fw.delayed_len = 0;
    }
#endif
    now_us = board_time_us();
    behind = now_us - fw.next_tick_us;
    if ((int32_t)behind >= 0 && behind > CRAWLER_MAX_CATCH_UP_TICKS * CRAWLER_TICK_US) {
        /* the main loop stalled: drop the missed ticks rather than run them in a burst */
        stats.ticks_late += behind / CRAWLER_TICK_US;
        fw.next_tick_us += (behind / CRAWLER_TICK_US) * CRAWLER_TICK_US;
        fw.next_clock_k = fw.sample_k; /* the sample grid moved: re-anchor it at once */
    }
    while ((int32_t)(now_us - fw.next_tick_us) >= 0) {
        uint32_t t0 = board_time_us(), cost;
        fw.tick_us = fw.next_tick_us;
        control_tick(fw.next_tick_us);
        cost = board_time_us() - t0;
        if (cost > stats.tick_cost_max_us) stats.tick_cost_max_us = cost;
        stats.tick_cost_sum_us += cost;
        ++stats.ticks;
        fw.next_tick_us += CRAWLER_TICK_US;
        tx_flush();
        receive();
        now_us = board_time_us();
    }
    tx_flush();
}

uint32_t crawler_tick_time_us(void) { return fw.tick_us; }

uint32_t crawler_idle_us(void)
{
    int32_t wait = (int32_t)(fw.next_tick_us - board_time_us());
    if (rx_ring.tail != rx_ring.head || tx_tail != tx_head) return 0u;
    return wait > 0 ? (uint32_t)wait : 0u;
}
