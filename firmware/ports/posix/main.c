/* The POSIX port: the firmware core as a Linux process, on a pseudo-terminal (default) or one TCP
 * client at a time on 127.0.0.1, with the bench stand-in (bench/standin.h) for the servos.
 * The first line on stdout is the device URI for `crawler … --device URI`. See `--help`.
 */
#define _XOPEN_SOURCE 700
#define _DEFAULT_SOURCE

#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <arpa/inet.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "crawler_board.h"
#include "crawler_fw.h"
#include "standin.h"

static const char USAGE[] =
    "usage: crawler-fw-posix [--tcp PORT] [--link PATH] [--fault SPEC]... [--clock-start US]\n"
    "                        [--max-travel MM] [--max-current A] [--max-speed MM_S] [--no-odometry]\n"
    "                        [--finish-line MM]\n"
    "\n"
    "The crawler reference firmware as a Linux process, with a bench stand-in for the servos\n"
    "(tracking lag, current model, crude odometry; docs/firmware.md). Prints the device URI on its\n"
    "first stdout line and serves until killed.\n"
    "\n"
    "  --tcp PORT        serve one client at a time on 127.0.0.1:PORT (0 = any free port) instead\n"
    "                    of a pty; prints serial:socket://127.0.0.1:PORT\n"
    "  --link PATH       also make PATH a symlink to the pty\n"
    "  --clock-start US  the device clock starts at US (e.g. 4294000000 to cross the 32-bit wrap soon)\n"
    "  --max-travel MM, --max-current A, --max-speed MM_S\n"
    "                    the firmware's own maxima per servo (default 15 mm, 10 A, 1000 mm/s)\n"
    "  --no-odometry     a robot that does not measure its distance\n"
    "  --finish-line MM  a finish-line sensor MM ahead of where each run starts from rest\n"
    "  --fault SPEC      behave wrongly on purpose, for testing hosts and conformance suites;\n"
    "                    SPEC is a comma-separated list, --fault may be repeated:\n";
/* (in two strings: C99 promises string literals of 4095 characters at most) */
static const char USAGE_FAULTS[] =
    "      corrupt=N          flip a bit in every Nth frame sent (its CRC fails)\n"
    "      drop-telemetry=N   leave out every Nth Telemetry frame\n"
    "      no-ack=ID          never answer the acked command with this id (0x27 or 39)\n"
    "      slow-ack=MS        answer acked commands MS milliseconds late\n"
    "      retry-twice        a retried command is carried out again (no retry detection)\n"
    "      watchdog-late      the watchdog trips only after 4x its timeout\n"
    "      no-watchdog        the watchdog never trips\n"
    "      start-late=US      Start commits US microseconds after the requested time\n"
    "      phase-error=DEG    servo 1 runs DEG degrees off its commanded phase\n"
    "      ignore-limits      Start is never refused for travel or speed\n"
    "      estop-one          EStop unpowers servo 0 only\n"
    "      stop-abrupt        Stop halts at once instead of decaying at alpha\n"
    "      telemetry-rate=PCT telemetry runs PCT percent slow\n"
    "      no-sample-clock    SampleClock only when telemetry starts\n"
    "      silent-unknown     unknown ids get no Nack\n"
    "      odometry-backwards Odometry counts down\n"
    "      clear-fault-ignored ClearFault is acked but clears nothing\n"
    "      no-speed-clip      commands clipped to the travel only, not the speed limit\n"
    "      no-overcurrent     a current above its limit is flagged, never faulted\n"
    "      ignore-duty        every wave runs at D = 0.5 whatever duty factor was staged\n"
    "      stop-clears-latch  a Stop in FAULT or ESTOP returns to IDLE\n"
    "      slow-status        Status at half the configured rate\n"
    "      watchdog-any-range an out-of-range ConfigureWatchdog timeout named as field 0, not 1\n"
    "      estop-exact-length an EStop with a payload is dropped (only 0 bytes e-stop)\n"
    "      comm-fault-every   a Fault COMM for every bad frame, not once as the bit is set\n"
    "      accept-unstaged    a Start of a servo with nothing staged is accepted\n"
    "      empty-mask         a Start whose mask selects no servo is accepted\n"
    "      latched-first      a latched fault is named before a bad length or field (v2's order)\n"
    "      fault-flag-one     the FAULT flag only on the servo a fault named (none if the device)\n"
    "      running-before-commit\n"
    "                         a deferred Start shows RUNNING from its Ack\n"
    "      clock-before-ack   ConfigureTelemetry sends its SampleClock(0) before the Ack\n"
    "      hold-command       a fault holds the servos at their command, not where they are\n"
    "      no-coupling        the coupling gain is taken as 0 (the phases never re-phase)\n"
    "      read-at-ack        a Start commits what was staged at its Ack, not at its time\n"
    "      comm-on-intact     an intact frame of a wrong length or value sets COMM\n"
    "      start-in-direct    a Start in DIRECT is accepted\n"
    "      past-start-commits a Start more than 1 s in the past commits at once\n"
    "      limits-raised      ConfigureLimits above the maxima is accepted\n"
    "      absent-servo-limits\n"
    "                         ConfigureLimits of a servo it lacks is Acked\n"
    "      empty-telemetry-mask\n"
    "                         telemetry with a mask selecting no servo is Acked\n"
    "      length-detail-zero a wrong length is Nacked BAD_VALUE with detail 0, not 0xFF\n"
    "      latched-accepts    acked commands are carried out in FAULT and ESTOP\n"
    "      watchdog-in-idle   the watchdog is armed in IDLE too\n"
    "      clear-stops-running\n"
    "                         ClearFault in RUNNING or STOPPING stops the servos\n"
    "      setpoint-ignored   a Setpoint in IDLE is ignored (never enters DIRECT)\n"
    "      watchdog-in-latched\n"
    "                         the watchdog stays armed in FAULT and ESTOP\n";
static const char USAGE_FAULTS2[] =
    "      seq-skip           Telemetry.seq counts by two, not the sample index\n"
    "      no-clock-at-start  no SampleClock(0) when telemetry starts (the later ones stay)\n"
    "      sync-echo-off      TimeSyncResponse echoes the host's time plus 1 microsecond\n"
    "      clock-rate=PCT     the device clock runs PCT percent slow\n"
    "      stage-starts       a StageWaveform in IDLE starts its servo at once\n"
    "      direct-stop-zero   Stop in DIRECT holds 0 mm, not the last command\n"
    "      latched-no-info    GetInfo is not answered in FAULT and ESTOP\n"
    "      watchdog-range-wide\n"
    "                         ConfigureWatchdog accepts any timeout from 1 ms\n"
    "      limits-one-servo   DeviceLimits for servo 0 only\n"
    "      nack-unacked       an unacked message of a wrong length is Nacked, not dropped\n"
    "      bad-frame-stops    a framing error stops the oscillator, as a Stop would\n"
    "      triangle-wave      the wave is a triangle, not a cosine (same phase and amplitude)\n";

static volatile sig_atomic_t stop_requested;
static int link_fd = -1;   /* where bytes go: the pty master or the TCP client */
static int listen_fd = -1; /* TCP only */
static int is_tcp;
static uint32_t clock_start_us;
static float finish_line_mm;
static struct timespec t0;
static crawler_board_info_t info = {
    2u, 1u, 0u, 1u, {15.0f, 15.0f, 15.0f, 15.0f}, {10.0f, 10.0f, 10.0f, 10.0f},
    {1000.0f, 1000.0f, 1000.0f, 1000.0f}};

/* ------------------------------------------------------------------------------ board hooks */

const crawler_board_info_t *board_info(void) { return &info; }

uint32_t board_time_us(void)
{
    struct timespec t;
    uint64_t us;
    clock_gettime(CLOCK_MONOTONIC, &t);
    us = (uint64_t)(t.tv_sec - t0.tv_sec) * 1000000u + (uint64_t)((t.tv_nsec - t0.tv_nsec) / 1000);
    /* the clock-rate fault: a board whose clock runs slow (its crystal off), as it counts */
    if (crawler_faults.clock_rate_error != 0.0f) us = (uint64_t)((double)us * (1.0 - crawler_faults.clock_rate_error));
    return (uint32_t)(us + clock_start_us);
}

size_t board_link_write(const uint8_t *data, size_t len)
{
    ssize_t n;
    if (link_fd < 0) return len; /* nobody connected: the bytes go nowhere, as on an open UART */
    n = write(link_fd, data, len);
    if (n < 0) {
        if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) return 0;
        if (is_tcp) {
            close(link_fd);
            link_fd = -1;
        }
        return len; /* EIO on a pty nobody has open: discard */
    }
    return (size_t)n;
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
    if (!info.has_odometry) return 0;
    *distance_mm = standin_distance_mm();
    return 1;
}

int board_finish_line(uint32_t *time_us)
{
    return info.has_finish_line && standin_finish_line(time_us);
}

float board_bus_voltage_v(void) { return 6.0f; }

/* ------------------------------------------------------------------------------ options */

static void die_usage(const char *what, const char *value)
{
    fprintf(stderr, "crawler-fw-posix: error: %s%s%s\n", what, value ? ": " : "", value ? value : "");
    exit(2);
}

static double number(const char *text, const char *what)
{
    char *end;
    double v;
    errno = 0;
    v = strtod(text, &end);
    if (errno || end == text || *end) die_usage(what, text);
    return v;
}

static void parse_faults(char *spec)
{
    char *item = strtok(spec, ",");
    while (item) {
        char *eq = strchr(item, '=');
        const char *value = eq ? eq + 1 : NULL;
        if (eq) *eq = '\0';
#define NEED_VALUE() do { if (!value) die_usage("fault needs a value", item); } while (0)
        if (!strcmp(item, "corrupt")) { NEED_VALUE(); crawler_faults.corrupt_every = (uint32_t)number(value, "corrupt=N"); }
        else if (!strcmp(item, "drop-telemetry")) { NEED_VALUE(); crawler_faults.drop_telemetry_every = (uint32_t)number(value, "drop-telemetry=N"); }
        else if (!strcmp(item, "no-ack")) {
            char *end;
            long id;
            NEED_VALUE();
            id = strtol(value, &end, 0);
            if (*end || id < 0 || id > 127) die_usage("no-ack=ID needs a message id 0..127", value);
            crawler_faults.no_ack_id = (int16_t)id;
        }
        else if (!strcmp(item, "slow-ack")) { NEED_VALUE(); crawler_faults.slow_ack_us = (uint32_t)(number(value, "slow-ack=MS") * 1000.0); }
        else if (!strcmp(item, "retry-twice")) crawler_faults.retry_acts_twice = 1;
        else if (!strcmp(item, "watchdog-late")) crawler_faults.watchdog_late = 1;
        else if (!strcmp(item, "no-watchdog")) crawler_faults.no_watchdog = 1;
        else if (!strcmp(item, "start-late")) { NEED_VALUE(); crawler_faults.start_late_us = (int32_t)number(value, "start-late=US"); }
        else if (!strcmp(item, "phase-error")) { NEED_VALUE(); crawler_faults.phase_error_deg = (float)number(value, "phase-error=DEG"); }
        else if (!strcmp(item, "ignore-limits")) crawler_faults.ignore_limits = 1;
        else if (!strcmp(item, "estop-one")) crawler_faults.estop_one = 1;
        else if (!strcmp(item, "stop-abrupt")) crawler_faults.stop_abrupt = 1;
        else if (!strcmp(item, "telemetry-rate")) { NEED_VALUE(); crawler_faults.telemetry_rate_error = (float)(number(value, "telemetry-rate=PCT") / 100.0); }
        else if (!strcmp(item, "no-sample-clock")) crawler_faults.no_sample_clock = 1;
        else if (!strcmp(item, "silent-unknown")) crawler_faults.silent_unknown = 1;
        else if (!strcmp(item, "odometry-backwards")) crawler_faults.odometry_backwards = 1;
        else if (!strcmp(item, "clear-fault-ignored")) crawler_faults.clear_fault_ignored = 1;
        else if (!strcmp(item, "no-speed-clip")) crawler_faults.no_speed_clip = 1;
        else if (!strcmp(item, "no-overcurrent")) crawler_faults.no_overcurrent = 1;
        else if (!strcmp(item, "ignore-duty")) crawler_faults.ignore_duty = 1;
        else if (!strcmp(item, "stop-clears-latch")) crawler_faults.stop_clears_latch = 1;
        else if (!strcmp(item, "slow-status")) crawler_faults.slow_status = 1;
        else if (!strcmp(item, "watchdog-any-range")) crawler_faults.watchdog_any_range = 1;
        else if (!strcmp(item, "estop-exact-length")) crawler_faults.estop_exact_length = 1;
        else if (!strcmp(item, "comm-fault-every")) crawler_faults.comm_fault_every = 1;
        else if (!strcmp(item, "accept-unstaged")) crawler_faults.accept_unstaged = 1;
        else if (!strcmp(item, "empty-mask")) crawler_faults.empty_mask = 1;
        else if (!strcmp(item, "latched-first")) crawler_faults.latched_first = 1;
        else if (!strcmp(item, "fault-flag-one")) crawler_faults.fault_flag_one = 1;
        else if (!strcmp(item, "running-before-commit")) crawler_faults.running_before_commit = 1;
        else if (!strcmp(item, "clock-before-ack")) crawler_faults.clock_before_ack = 1;
        else if (!strcmp(item, "hold-command")) crawler_faults.hold_command = 1;
        else if (!strcmp(item, "no-coupling")) crawler_faults.no_coupling = 1;
        else if (!strcmp(item, "read-at-ack")) crawler_faults.read_at_ack = 1;
        else if (!strcmp(item, "comm-on-intact")) crawler_faults.comm_on_intact = 1;
        else if (!strcmp(item, "start-in-direct")) crawler_faults.start_in_direct = 1;
        else if (!strcmp(item, "past-start-commits")) crawler_faults.past_start_commits = 1;
        else if (!strcmp(item, "limits-raised")) crawler_faults.limits_raised = 1;
        else if (!strcmp(item, "absent-servo-limits")) crawler_faults.absent_servo_limits = 1;
        else if (!strcmp(item, "empty-telemetry-mask")) crawler_faults.empty_telemetry_mask = 1;
        else if (!strcmp(item, "length-detail-zero")) crawler_faults.length_detail_zero = 1;
        else if (!strcmp(item, "latched-accepts")) crawler_faults.latched_accepts = 1;
        else if (!strcmp(item, "watchdog-in-idle")) crawler_faults.watchdog_in_idle = 1;
        else if (!strcmp(item, "clear-stops-running")) crawler_faults.clear_stops_running = 1;
        else if (!strcmp(item, "setpoint-ignored")) crawler_faults.setpoint_ignored = 1;
        else if (!strcmp(item, "watchdog-in-latched")) crawler_faults.watchdog_in_latched = 1;
        else if (!strcmp(item, "seq-skip")) crawler_faults.seq_skip = 1;
        else if (!strcmp(item, "no-clock-at-start")) crawler_faults.no_clock_at_start = 1;
        else if (!strcmp(item, "sync-echo-off")) crawler_faults.sync_echo_off = 1;
        else if (!strcmp(item, "clock-rate")) { NEED_VALUE(); crawler_faults.clock_rate_error = (float)(number(value, "clock-rate=PCT") / 100.0); }
        else if (!strcmp(item, "stage-starts")) crawler_faults.stage_starts = 1;
        else if (!strcmp(item, "direct-stop-zero")) crawler_faults.direct_stop_zero = 1;
        else if (!strcmp(item, "latched-no-info")) crawler_faults.latched_no_info = 1;
        else if (!strcmp(item, "watchdog-range-wide")) crawler_faults.watchdog_range_wide = 1;
        else if (!strcmp(item, "limits-one-servo")) crawler_faults.limits_one_servo = 1;
        else if (!strcmp(item, "nack-unacked")) crawler_faults.nack_unacked = 1;
        else if (!strcmp(item, "bad-frame-stops")) crawler_faults.bad_frame_stops = 1;
        else if (!strcmp(item, "triangle-wave")) crawler_faults.triangle_wave = 1;
        else die_usage("unknown fault (see --help)", item);
#undef NEED_VALUE
        if ((!strcmp(item, "corrupt") || !strcmp(item, "drop-telemetry")) && value && number(value, item) < 1)
            die_usage("every Nth frame needs N >= 1", value);
        item = strtok(NULL, ",");
    }
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

/* ------------------------------------------------------------------------------ links */

static int open_pty(char *name, size_t size)
{
    struct termios tio;
    int master = posix_openpt(O_RDWR | O_NOCTTY), slave;
    if (master < 0 || grantpt(master) || unlockpt(master) || !ptsname(master)) {
        perror("crawler-fw-posix: pty");
        exit(1);
    }
    strncpy(name, ptsname(master), size - 1);
    name[size - 1] = '\0';
    /* Keep a slave open ourselves, so the master never sees a hang-up between host sessions, and
       make the line raw: bytes, not a terminal. */
    slave = open(name, O_RDWR | O_NOCTTY);
    if (slave < 0 || tcgetattr(slave, &tio)) {
        perror("crawler-fw-posix: pty slave");
        exit(1);
    }
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    return master;
}

static int open_listener(int port)
{
    struct sockaddr_in addr;
    socklen_t len = sizeof addr;
    int one = 1, fd = socket(AF_INET, SOCK_STREAM, 0);
    if (fd < 0) {
        perror("crawler-fw-posix: socket");
        exit(1);
    }
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    memset(&addr, 0, sizeof addr);
    addr.sin_family = AF_INET;
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK); /* 127.0.0.1 only */
    addr.sin_port = htons((uint16_t)port);
    if (bind(fd, (struct sockaddr *)&addr, sizeof addr) || listen(fd, 1)) {
        fprintf(stderr, "crawler-fw-posix: error: cannot listen on 127.0.0.1:%d: %s\n", port, strerror(errno));
        exit(2);
    }
    getsockname(fd, (struct sockaddr *)&addr, &len);
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    return fd;
}

static void accept_client(void)
{
    int one = 1, fd = accept(listen_fd, NULL, NULL);
    if (fd < 0) return;
    if (link_fd >= 0) close(link_fd); /* a new host takes over the line */
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    link_fd = fd;
}

int main(int argc, char **argv)
{
    char name[128], *link_path = NULL;
    int i, port = -1;
    struct sigaction sa;
    for (i = 1; i < argc; ++i) {
        char *a = argv[i], *v = NULL;
        char *eq = strncmp(a, "--", 2) == 0 ? strchr(a, '=') : NULL;
        if (eq) { /* --option=value */
            *eq = '\0';
            v = eq + 1;
        }
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
            fputs(USAGE, stdout);
            fputs(USAGE_FAULTS, stdout);
            fputs(USAGE_FAULTS2, stdout);
            return 0;
        }
        if (!strcmp(a, "--no-odometry")) {
            if (v) die_usage("--no-odometry takes no value", v);
            info.has_odometry = 0;
            continue;
        }
        if (!v) {
            if (i + 1 >= argc) die_usage("option needs a value", a);
            v = argv[++i];
        }
        if (!strcmp(a, "--tcp")) {
            double p = number(v, "--tcp PORT");
            if (p < 0 || p > 65535 || p != (int)p) die_usage("--tcp PORT must be 0..65535", v);
            port = (int)p;
        } else if (!strcmp(a, "--finish-line")) {
            float mm = (float)number(v, "--finish-line MM");
            if (!(mm > 0)) die_usage("--finish-line MM must be positive", v);
            info.has_finish_line = 1;
            finish_line_mm = mm;
        } else if (!strcmp(a, "--link")) {
            link_path = v;
        } else if (!strcmp(a, "--fault")) {
            parse_faults(v);
        } else if (!strcmp(a, "--clock-start")) {
            double c = number(v, "--clock-start US");
            if (c < 0 || c > 4294967295.0) die_usage("--clock-start US must be 0..4294967295", v);
            clock_start_us = (uint32_t)c;
        } else if (!strcmp(a, "--max-travel") || !strcmp(a, "--max-current") || !strcmp(a, "--max-speed")) {
            float x = (float)number(v, a);
            unsigned s;
            if (!(x > 0)) die_usage("a maximum must be positive", v);
            for (s = 0; s < CRAWLER_BOARD_MAX_SERVOS; ++s) {
                if (a[6] == 't') info.max_travel_mm[s] = x;
                else if (a[6] == 'c') info.max_current_a[s] = x;
                else info.max_speed_mm_s[s] = x;
            }
        } else {
            die_usage("unknown option (see --help)", a);
        }
    }
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sa.sa_handler = SIG_IGN;
    sigaction(SIGPIPE, &sa, NULL);
    clock_gettime(CLOCK_MONOTONIC, &t0);

    if (port >= 0) {
        struct sockaddr_in addr;
        socklen_t len = sizeof addr;
        is_tcp = 1;
        listen_fd = open_listener(port);
        getsockname(listen_fd, (struct sockaddr *)&addr, &len);
        printf("serial:socket://127.0.0.1:%u\n", (unsigned)ntohs(addr.sin_port));
    } else {
        link_fd = open_pty(name, sizeof name);
        if (link_path) {
            unlink(link_path);
            if (symlink(name, link_path)) {
                fprintf(stderr, "crawler-fw-posix: error: cannot link %s: %s\n", link_path, strerror(errno));
                return 2;
            }
        }
        printf("serial:%s\n", link_path ? link_path : name);
    }
    fflush(stdout);

    standin_init(info.servo_count, board_time_us());
    standin_set_finish_line(finish_line_mm);
    crawler_init();
    while (!stop_requested) {
        fd_set rd;
        struct timeval tv;
        uint32_t idle = crawler_idle_us();
        int maxfd = -1, r;
        FD_ZERO(&rd);
        if (link_fd >= 0) {
            FD_SET(link_fd, &rd);
            maxfd = link_fd;
        }
        if (listen_fd >= 0) {
            FD_SET(listen_fd, &rd);
            if (listen_fd > maxfd) maxfd = listen_fd;
        }
        tv.tv_sec = 0;
        tv.tv_usec = (suseconds_t)(idle > 20000u ? 20000u : idle);
        r = select(maxfd + 1, &rd, NULL, NULL, &tv);
        if (r > 0 && listen_fd >= 0 && FD_ISSET(listen_fd, &rd)) accept_client();
        if (r > 0 && link_fd >= 0 && FD_ISSET(link_fd, &rd)) {
            uint8_t buf[512];
            ssize_t n = read(link_fd, buf, sizeof buf), k;
            if (n > 0) {
                for (k = 0; k < n; ++k) crawler_link_rx(buf[k]);
            } else if (is_tcp && (n == 0 || (errno != EAGAIN && errno != EINTR))) {
                close(link_fd); /* the host went away; the firmware runs on (its watchdog acts) */
                link_fd = -1;
            } else if (n < 0 && errno == EIO) {
                struct timespec pause = {0, 1000000};
                nanosleep(&pause, NULL);
            }
        }
        crawler_poll();
    }
    if (link_path) unlink(link_path);
    return 0;
}
