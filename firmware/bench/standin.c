/* The bench stand-in for the servos and the track: see standin.h. */
#include "standin.h"

#include "crawler_board.h"

static struct {
    unsigned n;
    float position_mm[CRAWLER_BOARD_MAX_SERVOS];
    float command_mm[CRAWLER_BOARD_MAX_SERVOS];
    float speed_mm_s[CRAWLER_BOARD_MAX_SERVOS];
    uint8_t powered[CRAWLER_BOARD_MAX_SERVOS];
    uint32_t last_us[CRAWLER_BOARD_MAX_SERVOS];
    int32_t distance_whole_mm; /* kept apart from the fraction, so float rounding does not grow */
    float distance_frac_mm;
    /* the finish line */
    float finish_mm, start_mm;
    uint32_t last_motion_us, crossed_us;
    uint8_t armed, crossed;
} s;

void standin_init(unsigned n_servos, uint32_t now_us)
{
    unsigned i;
    s.n = n_servos;
    s.distance_whole_mm = 0;
    s.distance_frac_mm = 0.0f;
    for (i = 0; i < CRAWLER_BOARD_MAX_SERVOS; ++i) {
        s.position_mm[i] = s.command_mm[i] = s.speed_mm_s[i] = 0.0f;
        s.powered[i] = 1;
        s.last_us[i] = now_us;
    }
    s.last_motion_us = now_us;
    s.armed = s.crossed = 0;
}

void standin_set_finish_line(float finish_mm) { s.finish_mm = finish_mm; }

int standin_finish_line(uint32_t *time_us)
{
    if (!s.crossed) return 0;
    s.crossed = 0;
    *time_us = s.crossed_us;
    return 1;
}

float standin_distance_mm(void) { return (float)s.distance_whole_mm + s.distance_frac_mm; }

static void watch_finish_line(float speed_mm_s, uint32_t now_us)
{
    float d = standin_distance_mm();
    if (s.finish_mm <= 0.0f) return;
    if (speed_mm_s > STANDIN_REST_MM_S || speed_mm_s < -STANDIN_REST_MM_S) {
        s.last_motion_us = now_us;
    } else if (now_us - s.last_motion_us > (uint32_t)(STANDIN_REST_S * 1e6f)) {
        s.armed = 1; /* at rest: the robot stands at a start line */
        s.start_mm = d;
    }
    if (s.armed && d - s.start_mm >= s.finish_mm) {
        s.armed = 0;
        s.crossed = 1;
        s.crossed_us = now_us;
    }
}

void standin_command(unsigned servo, float position_mm, int powered, uint32_t now_us)
{
    uint32_t dt_us = now_us - s.last_us[servo];
    float dt_s, move, max_move;
    if (servo >= s.n) return;
    if (dt_us > 100000u) dt_us = 100000u; /* a stalled loop is not a leap */
    dt_s = (float)dt_us * 1e-6f;
    s.last_us[servo] = now_us;
    move = 0.0f;
    if (s.powered[servo] && dt_s > 0.0f) {
        move = (s.command_mm[servo] - s.position_mm[servo]) * (dt_s / (STANDIN_TAU_S + dt_s));
        max_move = STANDIN_SLEW_MM_S * dt_s;
        if (move > max_move) move = max_move;
        if (move < -max_move) move = -max_move;
    }
    s.position_mm[servo] += move;
    s.speed_mm_s[servo] = dt_s > 0.0f ? move / dt_s : 0.0f;
    if (move < 0.0f) {
        s.distance_frac_mm += STANDIN_GAIN * -move / (float)s.n;
        if (s.distance_frac_mm >= 1.0f) {
            int32_t whole = (int32_t)s.distance_frac_mm;
            s.distance_whole_mm += whole;
            s.distance_frac_mm -= (float)whole;
        }
    }
    s.command_mm[servo] = position_mm;
    s.powered[servo] = (uint8_t)(powered != 0);
    watch_finish_line(s.speed_mm_s[servo], now_us);
}

void standin_read(unsigned servo, float *position_mm, float *current_a)
{
    float v, e;
    if (servo >= s.n) {
        *position_mm = *current_a = 0.0f;
        return;
    }
    *position_mm = s.position_mm[servo];
    if (!s.powered[servo]) {
        *current_a = 0.0f;
        return;
    }
    v = s.speed_mm_s[servo] < 0.0f ? -s.speed_mm_s[servo] : s.speed_mm_s[servo];
    e = s.command_mm[servo] - s.position_mm[servo];
    if (e < 0.0f) e = -e;
    *current_a = STANDIN_IDLE_A + STANDIN_A_PER_MM_S * v + STANDIN_A_PER_MM * e;
}


