/* The reference oscillator: see osc.h and docs/protocol.md, "The waveform". */
#include "osc.h"

#define TURN 4294967296.0 /* 2^32: one turn of a phase counter */

float osc_sin_turns(uint32_t phase)
{
    /* Fold the turn into [−1/4, 1/4] by sin(π − x) = sin(x), then an odd polynomial (Taylor to
     * x^11: error below 6e-8 on [−π/2, π/2]). Integer folding keeps it exact at the seams. */
    int64_t q = (int64_t)(int32_t)phase; /* [−2^31, 2^31): [−π, π) */
    float x, x2;
    if (q > ((int64_t)1 << 30)) q = ((int64_t)1 << 31) - q;
    else if (q < -((int64_t)1 << 30)) q = -((int64_t)1 << 31) - q;
    x = (float)q * (float)(2.0 * 3.14159265358979323846 / TURN);
    x2 = x * x;
    return x * (1.0f + x2 * (-1.0f / 6.0f + x2 * (1.0f / 120.0f + x2 * (-1.0f / 5040.0f
                + x2 * (1.0f / 362880.0f + x2 * (-1.0f / 39916800.0f))))));
}

static float exp_neg(float x)
{
    /* e^(−x) for 0 ≤ x ≤ 0.05 (α·dt): the series to x^6, error below 1e-11. */
    return 1.0f - x * (1.0f - x / 2.0f * (1.0f - x / 3.0f * (1.0f - x / 4.0f * (1.0f - x / 5.0f
                * (1.0f - x / 6.0f)))));
}

void osc_reset(osc_t *osc, unsigned n_servos)
{
    unsigned i;
    osc->n = n_servos;
    for (i = 0; i < CRAWLER_BOARD_MAX_SERVOS; ++i) {
        osc_servo_t *s = &osc->servo[i];
        s->running = 0;
        s->phase = s->increment = s->target_phase = 0;
        s->amplitude_mm = s->target_amplitude_mm = 0.0f;
        s->offset_mm = s->target_offset_mm = 0.0f;
        s->decay = 1.0f;
        s->coupling_turns = 0.0f;
        s->duty = 0.5f;
        s->rise_scale = s->fall_scale = 1.0f;
    }
}

void osc_adopt(osc_t *osc, unsigned i, const osc_wave_t *w, uint32_t tick_us)
{
    osc_servo_t *s = &osc->servo[i];
    float dt_s = (float)tick_us * 1e-6f;
    /* f·dt turns exactly in integers: raw × 0.001 Hz × tick µs × 1e-6 × 2^32 */
    s->increment = (uint32_t)(((uint64_t)w->frequency_raw * tick_us * 4294967296ull + 500000000ull)
                              / 1000000000ull);
    s->target_phase = (uint32_t)(((uint64_t)w->phase_raw * 4294967296ull + 18000u) / 36000u);
    s->target_amplitude_mm = (float)w->amplitude_raw * 0.01f;
    s->target_offset_mm = (float)w->offset_raw * 0.01f;
    s->duty = (float)w->duty_raw * 0.004f;
    s->rise_scale = 1.0f / (2.0f * s->duty);
    s->fall_scale = 1.0f / (2.0f * (1.0f - s->duty));
    s->coupling_turns = (float)w->coupling_raw * 0.01f * dt_s * (float)(TURN / (2.0 * 3.14159265358979323846));
    s->decay = exp_neg((float)w->alpha_raw * 0.2f * dt_s);
    s->running = 1;
}

void osc_start(osc_t *osc, unsigned i, float position_mm, uint32_t late_us, uint32_t tick_us)
{
    osc_servo_t *s = &osc->servo[i];
    s->phase = s->target_phase + (uint32_t)(((uint64_t)s->increment * late_us) / tick_us);
    s->amplitude_mm = 0.0f;
    s->offset_mm = position_mm;
}

void osc_stop(osc_t *osc, unsigned i)
{
    osc->servo[i].target_amplitude_mm = 0.0f;
}

void osc_step(osc_t *osc)
{
    uint32_t step[CRAWLER_BOARD_MAX_SERVOS];
    unsigned i, j;
    for (i = 0; i < osc->n; ++i) {
        const osc_servo_t *s = &osc->servo[i];
        float pull = 0.0f;
        if (!s->running) continue;
        for (j = 0; j < osc->n; ++j) {
            const osc_servo_t *o = &osc->servo[j];
            if (j == i || !o->running) continue;
            /* e_ij = (φ_j − p_j) − (φ_i − p_i), exact in turn counters: locked servos (an error of
               exactly 0, the usual case at one frequency) cost no sine */
            uint32_t e = (o->phase - o->target_phase) - (s->phase - s->target_phase);
            if (e != 0u) pull += osc_sin_turns(e);
        }
        step[i] = s->increment;
        if (pull != 0.0f) {
            float d = s->coupling_turns * pull;
            step[i] += (uint32_t)(int32_t)(d < 0.0f ? d - 0.5f : d + 0.5f);
        }
    }
    for (i = 0; i < osc->n; ++i) {
        osc_servo_t *s = &osc->servo[i];
        if (!s->running) continue;
        s->phase += step[i];
        s->amplitude_mm = s->target_amplitude_mm + (s->amplitude_mm - s->target_amplitude_mm) * s->decay;
        s->offset_mm = s->target_offset_mm + (s->offset_mm - s->target_offset_mm) * s->decay;
    }
}

float osc_position_mm(const osc_t *osc, unsigned i)
{
    const osc_servo_t *s = &osc->servo[i];
    uint32_t theta = s->phase;
    if (s->duty != 0.5f) {
        /* θ = φ/(2D) while φ ≤ 2πD, else (φ + 2π(1 − 2D)) / (2(1 − D)), in turns */
        float u = (float)s->phase * (1.0f / 4294967296.0f);
        float t = u <= s->duty ? u * s->rise_scale : (u + 1.0f - 2.0f * s->duty) * s->fall_scale;
        if (t >= 1.0f) t -= 1.0f;
        theta = (uint32_t)(t * 4294967040.0f);
    }
    return s->amplitude_mm * osc_sin_turns(theta + 0x40000000u) + s->offset_mm;
}

int osc_settled(const osc_t *osc)
{
    unsigned i;
    for (i = 0; i < osc->n; ++i) {
        const osc_servo_t *s = &osc->servo[i];
        if (s->running && (s->target_amplitude_mm != 0.0f || s->amplitude_mm >= 0.001f)) return 0;
    }
    return 1;
}
