/* hil_robot_sim: a simulated robot behind the C driver library (hil_driver.c), for tests and for
 * the conformance checker: a POSIX UDP socket, the library ticked every --tick-ms on absolute
 * deadlines, and a servo plant in which each motor's measured position follows the servo
 * reference with a first-order lag (time constant --lag-ms) and the measured velocity is its mean
 * over the time since the previous tick; torques are 0, no truth (q, tip) is sent.
 * Ticks the process was late for are run when it wakes, in order, up to one plan step's worth (and
 * one late tick at least), as the Python emulator does (counted "late_ticks"): the simulated robot's
 * servo and plant run on while the process that computes them is descheduled, so that lateness must
 * not reach the motion. Further behind, the older deadlines are skipped, as a real driver skips them
 * (the library counts them as missed ticks) and the plant follows the last reference meanwhile.
 *
 * Usage: hil_robot_sim --port P [--host H] [--tick-ms T] [--key-file F] [--brake-decel A]
 *                      [--lag-ms L] [--summary-json F]
 *   --port P        UDP port to listen on (0: any free one; the bound one is printed)
 *   --host H        IPv4 address to bind (default 127.0.0.1)
 *   --tick-ms T     the driver's control tick, ms, 1 .. 10 (default 10; any value, e.g. 4)
 *   --key-file F    the pre-shared key: at least 32 hex digits, mode 0600 or stricter
 *                   ('python -m cosim hil-key F' writes one); without it the host must be loopback
 *   --brake-decel A the driver's own braking deceleration, rad/s^2 (default 100)
 *   --lag-ms L      the plant's time constant, ms (default 2; 0: the plant is the reference)
 *   --summary-json F  the driver's counters as JSON, written at exit
 * It prints "listening on HOST:PORT" on stdout once bound, runs until SIGTERM or SIGINT and
 * then exits with status 0 (2 for a usage or key-file error, 1 for a socket error).
 * The plant restarts at the HELLO's theta0 (at rest) when a session without RESUME becomes current,
 * and when the first session of the process does (a restarted process has no plant to keep).
 */
#define _POSIX_C_SOURCE 200809L
#include "hil_driver.h"

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

static volatile sig_atomic_t stop_requested = 0;

static void on_signal(int sig) {
    (void)sig;
    stop_requested = 1;
}

static uint64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static int urandom_fd = -1;

static int random_bytes(void *user, uint8_t *buf, size_t n) {
    (void)user;
    while (n > 0) {
        ssize_t got = read(urandom_fd, buf, n);
        if (got <= 0) {
            if (got < 0 && errno == EINTR) continue;
            return -1;
        }
        buf += got;
        n -= (size_t)got;
    }
    return 0;
}

/* Reads a key file: 0 and the key, or 2 after printing why not. */
static int load_key(const char *path, uint8_t *psk, size_t *psk_len) {
    struct stat st;
    FILE *f;
    int c, high = -1, comment = 0, at_line_start = 1;
    size_t n = 0, digits = 0;
    if (stat(path, &st) != 0) {
        fprintf(stderr, "hil_robot_sim: --key-file %s: cannot read it: %s\n", path, strerror(errno));
        return 2;
    }
    if (!S_ISREG(st.st_mode)) {
        fprintf(stderr, "hil_robot_sim: --key-file %s: expected a regular file\n", path);
        return 2;
    }
    if (st.st_mode & 077) {
        fprintf(stderr, "hil_robot_sim: key file %s has mode %04o: it is readable or writable by group or "
                        "others; expected 0600 or stricter (chmod 600 %s)\n",
                path, (unsigned)(st.st_mode & 07777), path);
        return 2;
    }
    f = fopen(path, "r");
    if (f == NULL) {
        fprintf(stderr, "hil_robot_sim: --key-file %s: cannot open it: %s\n", path, strerror(errno));
        return 2;
    }
    while ((c = fgetc(f)) != EOF) {
        int v;
        if (c == '\n') { comment = 0; at_line_start = 1; continue; }
        if (comment || c == ' ' || c == '\t' || c == '\r') continue;
        if (c == '#' && at_line_start) { comment = 1; continue; }
        at_line_start = 0;
        if (c >= '0' && c <= '9') v = c - '0';
        else if (c >= 'a' && c <= 'f') v = c - 'a' + 10;
        else if (c >= 'A' && c <= 'F') v = c - 'A' + 10;
        else {
            fclose(f);
            fprintf(stderr, "hil_robot_sim: key file %s: expected hex digits only (0-9, a-f), got '%c'\n", path, c);
            return 2;
        }
        digits++;
        if (high < 0) high = v;
        else {
            if (n == HIL_MAX_PSK_BYTES) {
                fclose(f);
                fprintf(stderr, "hil_robot_sim: key file %s: expected at most %u hex digits\n", path,
                        2u * HIL_MAX_PSK_BYTES);
                return 2;
            }
            psk[n++] = (uint8_t)(high << 4 | v);
            high = -1;
        }
    }
    fclose(f);
    if (digits < 2u * HIL_MIN_PSK_BYTES || digits % 2) {
        fprintf(stderr, "hil_robot_sim: key file %s: expected an even number of at least %u hex digits, got %zu "
                        "(write one with 'python -m cosim hil-key %s')\n", path, 2u * HIL_MIN_PSK_BYTES, digits, path);
        return 2;
    }
    *psk_len = n;
    return 0;
}

typedef struct {
    double theta[HIL_N_MOTORS], theta_dot[HIL_N_MOTORS];
} plant;

static void plant_measure(const plant *p, hil_measurement *m) {
    memset(m, 0, sizeof *m);
    memcpy(m->theta_rad, p->theta, sizeof p->theta);
    memcpy(m->theta_dot_rad_s, p->theta_dot, sizeof p->theta_dot);
}

/* The plant over dt_s toward the servo reference it was given last (held when no new one comes,
 * e.g. over ticks the loop ran late): a first-order lag of time constant lag_s; the velocity is
 * the mean over dt_s. */
static void plant_advance(plant *p, const hil_servo_ref *ref, double dt_s, double lag_s) {
    double alpha = lag_s > 0 ? 1.0 - exp(-dt_s / lag_s) : 1.0;
    int i;
    if (!(dt_s > 0)) return;
    for (i = 0; i < HIL_N_MOTORS; i++) {
        double next = p->theta[i] + (ref->theta_rad[i] - p->theta[i]) * alpha;
        p->theta_dot[i] = (next - p->theta[i]) / dt_s;
        p->theta[i] = next;
    }
}

static int sock_fd = -1;

static void send_datagram(void *user, const uint8_t *data, size_t len, const hil_addr *to) {
    struct sockaddr_in sa;
    unsigned long *errors = (unsigned long *)user;
    memset(&sa, 0, sizeof sa);
    sa.sin_family = AF_INET;
    sa.sin_addr.s_addr = to->host; /* kept in network order, as recvfrom gave it */
    sa.sin_port = to->port;
    if (sendto(sock_fd, data, len, 0, (struct sockaddr *)&sa, sizeof sa) < 0) (*errors)++;
}

static void write_summary(const char *path, const hil_driver *d, double tick_ms, unsigned long send_errors,
                          unsigned long late_ticks) {
    const hil_counters *c = hil_driver_counters(d);
    FILE *f;
    int i, first = 1;
    char tmp[4096];
    if (path == NULL) return;
    if (snprintf(tmp, sizeof tmp, "%s.tmp", path) >= (int)sizeof tmp) return;
    f = fopen(tmp, "w");
    if (f == NULL) {
        fprintf(stderr, "hil_robot_sim: --summary-json %s: cannot write it: %s\n", path, strerror(errno));
        return;
    }
    fprintf(f, "{\"protocol\": 3, \"tick_ms\": %.17g, \"dropped\": {", tick_ms);
    for (i = 0; i < HIL_DROP_COUNT; i++) {
        if (!c->dropped[i]) continue;
        fprintf(f, "%s\"%s\": %u", first ? "" : ", ", hil_drop_reason_name(i), c->dropped[i]);
        first = 0;
    }
    fprintf(f, "}, \"auth_dropped\": %u, \"received\": %u, \"ticks\": %u, \"states_sent\": %u, "
               "\"welcomes_sent\": %u, \"restarts_sent\": %u, \"restart_suppressed\": %u, \"hello_refused\": %u, "
               "\"pending_sessions\": %u, \"sessions\": %u, \"commands_applied\": %u, \"foreign_applied\": %u, "
               "\"missed_commands\": %u, \"plan_points_followed\": %u, \"braking_ticks\": %u, "
               "\"plans_entered_late\": %u, \"interp_clamps\": %u, \"missed_ticks\": %u, \"bad_measurements\": %u, "
               "\"send_errors\": %lu, \"late_ticks\": %lu}\n",
            c->auth_dropped, c->received, c->ticks, c->states_sent, c->welcomes_sent, c->restarts_sent,
            c->restart_suppressed, c->hello_refused, c->pending_sessions, c->sessions, c->commands_applied,
            c->foreign_applied, c->missed_commands, c->plan_points_followed, c->braking_ticks,
            c->plans_entered_late, c->interp_clamps, c->missed_ticks, c->bad_measurements, send_errors, late_ticks);
    if (fclose(f) != 0 || rename(tmp, path) != 0)
        fprintf(stderr, "hil_robot_sim: --summary-json %s: cannot write it: %s\n", path, strerror(errno));
}

static int parse_double(const char *name, const char *text, double lo, double hi, double *out) {
    char *end;
    double v = strtod(text, &end);
    if (end == text || *end != '\0' || !isfinite(v) || v < lo || v > hi) {
        fprintf(stderr, "hil_robot_sim: %s: expected a number %g .. %g, got '%s'\n", name, lo, hi, text);
        return 2;
    }
    *out = v;
    return 0;
}

static void usage(void) {
    fprintf(stderr, "usage: hil_robot_sim --port P [--host H] [--tick-ms T] [--key-file F] [--brake-decel A] "
                    "[--lag-ms L] [--summary-json F]\n");
}

int main(int argc, char **argv) {
    const char *host = "127.0.0.1", *key_file = NULL, *summary = NULL;
    double port_d = -1, tick_ms = 10.0, brake = 100.0, lag_ms = 2.0;
    uint8_t psk[HIL_MAX_PSK_BYTES];
    size_t psk_len = 0;
    static hil_driver d; /* static: it is large, and a robot would keep it so too */
    hil_driver_config cfg;
    char err[256];
    struct sockaddr_in sa;
    socklen_t sa_len = sizeof sa;
    struct sigaction act;
    unsigned long send_errors = 0, late_ticks = 0;
    uint64_t tick_ns, next_tick, plant_ns = 0, catch_up;
    hil_servo_ref last_ref;
    int have_ref = 0;
    plant p;
    int i, plant_started = 0;

    for (i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        int r = 0;
        if (v == NULL) { usage(); fprintf(stderr, "hil_robot_sim: %s: expected a value\n", a); return 2; }
        if (strcmp(a, "--port") == 0) r = parse_double("--port", v, 0, 65535, &port_d);
        else if (strcmp(a, "--host") == 0) host = v;
        else if (strcmp(a, "--tick-ms") == 0) r = parse_double("--tick-ms", v, 1, 10, &tick_ms);
        else if (strcmp(a, "--key-file") == 0) key_file = v;
        else if (strcmp(a, "--brake-decel") == 0) r = parse_double("--brake-decel", v, 1e-9, 1e12, &brake);
        else if (strcmp(a, "--lag-ms") == 0) r = parse_double("--lag-ms", v, 0, 1000, &lag_ms);
        else if (strcmp(a, "--summary-json") == 0) summary = v;
        else { usage(); fprintf(stderr, "hil_robot_sim: unknown option '%s'\n", a); return 2; }
        if (r) return r;
        i++;
    }
    if (port_d < 0 || port_d != floor(port_d)) {
        usage();
        fprintf(stderr, "hil_robot_sim: --port: expected an integer 0 .. 65535\n");
        return 2;
    }
    memset(&sa, 0, sizeof sa);
    sa.sin_family = AF_INET;
    sa.sin_port = htons((uint16_t)port_d);
    if (inet_pton(AF_INET, host, &sa.sin_addr) != 1) {
        fprintf(stderr, "hil_robot_sim: --host: expected an IPv4 address, got '%s'\n", host);
        return 2;
    }
    if (key_file != NULL) {
        int r = load_key(key_file, psk, &psk_len);
        if (r) return r;
    } else if ((ntohl(sa.sin_addr.s_addr) >> 24) != 127) {
        fprintf(stderr, "hil_robot_sim: no --key-file, but %s is not a loopback address; an unauthenticated HIL "
                        "link is allowed on loopback only: write a key with 'python -m cosim hil-key F'\n", host);
        return 2;
    } else {
        fprintf(stderr, "hil_robot_sim: no key file: unauthenticated, allowed because it listens on loopback only\n");
    }
    urandom_fd = open("/dev/urandom", O_RDONLY);
    if (urandom_fd < 0) {
        fprintf(stderr, "hil_robot_sim: cannot open /dev/urandom: %s\n", strerror(errno));
        return 1;
    }
    tick_ns = (uint64_t)llround(tick_ms * 1e6);
    catch_up = HIL_STEP_NS / tick_ns < 2 ? 2 : HIL_STEP_NS / tick_ns; /* late ticks run, at most */
    hil_driver_config_default(&cfg);
    cfg.psk = psk_len ? psk : NULL;
    cfg.psk_len = psk_len;
    cfg.tick_ns = (uint32_t)tick_ns;
    cfg.brake_decel_rad_s2 = brake;
    cfg.random = random_bytes;
    cfg.send = send_datagram;
    cfg.send_user = &send_errors;
    if (hil_driver_init(&d, &cfg, err, sizeof err) != HIL_OK) {
        fprintf(stderr, "hil_robot_sim: %s\n", err);
        return 2;
    }
    memset(psk, 0, sizeof psk);

    sock_fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (sock_fd < 0 || bind(sock_fd, (struct sockaddr *)&sa, sizeof sa) != 0 ||
        getsockname(sock_fd, (struct sockaddr *)&sa, &sa_len) != 0) {
        fprintf(stderr, "hil_robot_sim: cannot bind UDP %s:%.0f: %s\n", host, port_d, strerror(errno));
        return 1;
    }
    memset(&act, 0, sizeof act);
    act.sa_handler = on_signal;
    sigemptyset(&act.sa_mask);
    sigaction(SIGTERM, &act, NULL);
    sigaction(SIGINT, &act, NULL);
    printf("listening on %s:%u\n", host, (unsigned)ntohs(sa.sin_port));
    fflush(stdout);

    memset(&p, 0, sizeof p);
    next_tick = now_ns();
    while (!stop_requested) {
        uint64_t now = now_ns();
        struct timeval tv;
        fd_set fds;
        uint64_t wait_ns;
        int ready;
        if (now >= next_tick) {
            hil_measurement m;
            hil_servo_ref ref;
            if (now >= next_tick + tick_ns) { /* late: this tick's successor is due too */
                uint64_t due = (now - next_tick) / tick_ns + 1;
                if (due > catch_up) { /* the oldest ones are skipped (the library counts them) */
                    next_tick += (due - catch_up) * tick_ns;
                    due = catch_up;
                }
                if (due > 1) late_ticks++; /* run now, the next iteration runs its successor */
            }
            /* the robot moved toward the last reference since the previous tick (longer after a skip) */
            if (have_ref) plant_advance(&p, &last_ref, (double)(next_tick - plant_ns) * 1e-9, lag_ms * 1e-3);
            plant_ns = next_tick;
            plant_measure(&p, &m);
            if (hil_driver_tick(&d, next_tick, &m, &ref) == HIL_OK) {
                last_ref = ref;
                have_ref = 1;
            }
            next_tick += tick_ns;
            continue;
        }
        wait_ns = next_tick - now; /* select: microseconds, where poll would round to milliseconds */
        tv.tv_sec = (time_t)(wait_ns / 1000000000u);
        tv.tv_usec = (suseconds_t)(wait_ns % 1000000000u / 1000u);
        FD_ZERO(&fds);
        FD_SET(sock_fd, &fds);
        ready = select(sock_fd + 1, &fds, NULL, NULL, &tv);
        if (ready > 0) {
            for (;;) {
                uint8_t buf[HIL_MAX_DATAGRAM_BYTES + 64];
                struct sockaddr_in from;
                socklen_t from_len = sizeof from;
                hil_addr addr;
                hil_session_start start;
                ssize_t n = recvfrom(sock_fd, buf, sizeof buf, MSG_DONTWAIT, (struct sockaddr *)&from, &from_len);
                if (n < 0) break;
                addr.host = from.sin_addr.s_addr;
                addr.port = from.sin_port;
                hil_driver_receive(&d, buf, (size_t)n, &addr, now_ns());
                if (hil_driver_take_session_start(&d, &start) && (!start.resume || !plant_started)) {
                    hil_measurement m;
                    /* a new run (or the first session of this process, which has no plant to keep):
                     * the simulated robot starts at the HELLO's posture, at rest */
                    plant_started = 1;
                    memcpy(p.theta, start.hello.theta0_rad, sizeof p.theta);
                    memset(p.theta_dot, 0, sizeof p.theta_dot);
                    have_ref = 0; /* the old reference does not apply to the moved plant */
                    plant_measure(&p, &m);
                    hil_driver_reset_motion(&d, &m);
                }
            }
        }
    }
    write_summary(summary, &d, tick_ms, send_errors, late_ticks);
    close(sock_fd);
    close(urandom_fd);
    return 0;
}
