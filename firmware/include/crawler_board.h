/* The board interface: everything the portable firmware core needs from the hardware.
 *
 * A port is one C file that defines these functions (see ports/posix and ports/mps2-an385) and a
 * main() that calls crawler_init() once and crawler_poll() forever. The core never touches
 * hardware except through these hooks, never allocates memory and never blocks in them.
 *
 * Units are in the names: microseconds, millimetres, amperes, volts. Positions are measured from
 * the centre of the slide, positive forward. Servo 0 is the rear slider, servo 1 the front one.
 *
 * Received link bytes go the other way: the port's UART receive interrupt (or its read loop) hands
 * each byte to crawler_link_rx() (crawler_fw.h), which only stores it in a ring buffer; frames are
 * decoded later in crawler_poll(), in the main loop.
 */
#ifndef CRAWLER_BOARD_H
#define CRAWLER_BOARD_H

#include <stddef.h>
#include <stdint.h>

#define CRAWLER_BOARD_MAX_SERVOS 4u

/* What the board is: fixed for the life of the firmware, read once at crawler_init(). */
typedef struct {
    uint8_t servo_count;         /* 1 … CRAWLER_BOARD_MAX_SERVOS */
    uint8_t has_odometry;        /* board_odometry_mm() measures distance: Capability ODOMETRY */
    uint8_t has_finish_line;     /* board_finish_line() reports a sensor: Capability FINISH_LINE */
    uint8_t has_current_sense;   /* board_servo_read() measures current: Capability CURRENT_SENSE */
    /* The hardware's own maxima, per servo: ConfigureLimits may lower them, never raise them. */
    float max_travel_mm[CRAWLER_BOARD_MAX_SERVOS];   /* |position| from centre */
    float max_current_a[CRAWLER_BOARD_MAX_SERVOS];   /* over-current threshold */
    float max_speed_mm_s[CRAWLER_BOARD_MAX_SERVOS];  /* commanded speed */
} crawler_board_info_t;

/* The board's description (a pointer to a constant, valid for ever). */
const crawler_board_info_t *board_info(void);

/* A free-running microsecond clock, 32 bits, wrapping every 2^32 µs (71.6 min). It must be
 * monotonic between wraps and tick at 1 MHz within the crystal's tolerance. The core compares
 * times only by signed differences, so the wrap is harmless. Called from the main loop only. */
uint32_t board_time_us(void);

/* Queue bytes for transmission on the link; returns how many were taken (0 … len) without
 * blocking. The core keeps the rest in its own buffer and offers them again on the next poll. */
size_t board_link_write(const uint8_t *data, size_t len);

/* Drive one servo. `position_mm` is already limited (travel, speed) by the core; with
 * `powered` 0 the motor must be unpowered at once (EStop), whatever the position says. Called
 * once per control tick for every servo, in servo order. */
void board_servo_command(unsigned servo, float position_mm, int powered);

/* Measure one servo now: its slider position and its motor current (0 if the board cannot sense
 * current). Called once per control tick for every servo, after board_servo_command(). */
void board_servo_read(unsigned servo, float *position_mm, float *current_a);

/* The distance the robot has travelled along the track since power-on, in mm; returns 0 if it
 * cannot be measured now (and always, on a board without odometry). The core measures "since the
 * last Start" by subtracting the value it read at the Start. */
int board_odometry_mm(float *distance_mm);

/* A finish-line sensor: returns 1 once per crossing, with the device time of the crossing in
 * *time_us; 0 otherwise (and always, on a board without one). */
int board_finish_line(uint32_t *time_us);

/* Supply voltage at the motor drivers, in volts (reported in Status). */
float board_bus_voltage_v(void);

#endif /* CRAWLER_BOARD_H */
