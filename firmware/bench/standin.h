/* The bench stand-in for the servos and the track: not physics, just enough for a host to see a
 * plausible robot. Both the POSIX and the Cortex-M port use it in place of real servo drivers.
 *
 * - Tracking: each slider follows its command through a first-order lag (time constant
 *   STANDIN_TAU_S, backward Euler), at most STANDIN_SLEW_MM_S fast. Unpowered, it stays put.
 * - Current: powered, STANDIN_IDLE_A + STANDIN_A_PER_MM_S × |speed| + STANDIN_A_PER_MM × |command −
 *   position| (a holding and a moving load); unpowered, 0.
 * - Odometry: the body advances STANDIN_GAIN times the mean rearward travel of the sliders (each
 *   slider pushes the robot forward only while it moves backward, like the wedge's ratchet), so a
 *   sinusoid of amplitude A at f crawls at about 4·A·f whatever the phase, spine or friction.
 * - Finish line (optional): a sensor STANDIN finish_mm ahead of where the robot stood when its
 *   sliders last began to move after STANDIN_REST_S at rest; it fires once per such start.
 */
#ifndef CRAWLER_STANDIN_H
#define CRAWLER_STANDIN_H

#include <stdint.h>

#define STANDIN_TAU_S 0.008f
#define STANDIN_SLEW_MM_S 600.0f
#define STANDIN_IDLE_A 0.12f
#define STANDIN_A_PER_MM_S 0.002f
#define STANDIN_A_PER_MM 0.05f
#define STANDIN_GAIN 2.0f
#define STANDIN_REST_S 0.2f
#define STANDIN_REST_MM_S 1.0f

void standin_init(unsigned n_servos, uint32_t now_us);
/* A new command for one servo at device time now_us (the model runs up to now first: the time
 * since this servo's last command, at most 100 ms). */
void standin_command(unsigned servo, float position_mm, int powered, uint32_t now_us);
void standin_read(unsigned servo, float *position_mm, float *current_a);
/* The distance travelled since standin_init, in mm. */
float standin_distance_mm(void);
/* Put a finish-line sensor this far ahead of each start from rest (0 = none). */
void standin_set_finish_line(float finish_mm);
/* 1 once per crossing of the finish line, with the device time it was crossed. */
int standin_finish_line(uint32_t *time_us);

#endif /* CRAWLER_STANDIN_H */
