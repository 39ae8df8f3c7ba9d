/* The reference oscillator (the paper's eq. 12), in the form docs/protocol.md gives for a firmware.
 *
 * Phases are 32-bit turn counters (2^32 = one turn = 2π), so the phase wraps for free and two
 * servos driven at one frequency keep their phase difference exactly, tick after tick; amplitude
 * and offset are floats in mm, advanced exactly, a ← A + (a − A)·e^(−α·dt).
 */
#ifndef CRAWLER_OSC_H
#define CRAWLER_OSC_H

#include <stdint.h>

#include "crawler_board.h"

typedef struct {
    uint8_t running;
    uint32_t phase;        /* φ_i in turns × 2^32 */
    uint32_t increment;    /* 2π·f_i·dt in the same units */
    uint32_t target_phase; /* p_i */
    float amplitude_mm, target_amplitude_mm;
    float offset_mm, target_offset_mm;
    float decay;           /* e^(−α_i·dt) */
    float coupling_turns;  /* k_i·dt / 2π × 2^32: the phase step per unit of sin(error) */
    float duty;            /* D */
    float rise_scale, fall_scale; /* 1/(2D) and 1/(2(1 − D)) */
} osc_servo_t;

typedef struct {
    osc_servo_t servo[CRAWLER_BOARD_MAX_SERVOS];
    unsigned n;
} osc_t;

/* The targets of one servo, in wire units (the raw values StageWaveform and StageShape carry). */
typedef struct {
    uint16_t amplitude_raw;  /* 0.01 mm */
    uint16_t frequency_raw;  /* 0.001 Hz */
    uint16_t phase_raw;      /* 0.01 ° */
    int16_t offset_raw;      /* 0.01 mm */
    uint8_t duty_raw;        /* 0.004 */
    uint16_t coupling_raw;   /* 0.01 /s */
    uint8_t alpha_raw;       /* 0.2 /s */
} osc_wave_t;

void osc_reset(osc_t *osc, unsigned n_servos);
/* Adopt new targets for servo i (it runs from now on). */
void osc_adopt(osc_t *osc, unsigned i, const osc_wave_t *wave, uint32_t tick_us);
/* Start servo i from rest: φ = p advanced by `late_us` (the time since the requested start), a = 0,
 * o = `position_mm`. */
void osc_start(osc_t *osc, unsigned i, float position_mm, uint32_t late_us, uint32_t tick_us);
/* Soft stop of servo i: its target amplitude becomes 0. */
void osc_stop(osc_t *osc, unsigned i);
/* One control period: explicit Euler for the phases (coupling at the old phases), exact decay. */
void osc_step(osc_t *osc);
/* Where servo i should be now, in mm. */
float osc_position_mm(const osc_t *osc, unsigned i);
/* Every running servo's target amplitude is 0 and its amplitude below 1 µm. */
int osc_settled(const osc_t *osc);

/* sin of a turn counter (2^32 = 2π), within 2e-7: no libm, a few float multiplies. */
float osc_sin_turns(uint32_t phase);

#endif /* CRAWLER_OSC_H */
