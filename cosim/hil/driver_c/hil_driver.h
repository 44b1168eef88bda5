/* hil_driver: the robot side of the HIL protocol v3, as a library for a robot's own control loop.
 *
 * A robot vendor calls it from the robot's control loop, once per control tick; it needs nothing
 * but the C99 standard library. It opens no socket and reads no clock: the caller passes every
 * received UDP datagram in (hil_driver_receive), takes the datagrams to send from an outbox or a
 * send callback (each with its destination), and passes its monotonic clock in on every call.
 * It keeps no heap memory: a hil_driver is a plain struct the caller owns (static storage is fine).
 *
 * What it does (docs/hil-protocol.md, version 3, is the normative description):
 *   - the bytes: encode and decode of every v3 datagram, every check in the documented order,
 *     one drop counter per reason (hil_drop_reason);
 *   - authentication: HMAC-SHA256 of its own (hil_hmac_sha256), tags compared in constant time;
 *   - the session: a HELLO earns a WELCOME and a *pending* session; its first authentic COMMAND
 *     makes it current; sequence numbers, duplicate / late / replayed rules; BYE; a RESTART
 *     notice (at most one per 50 ms) for a COMMAND or BYE of a session that is not current or
 *     pending (its boot id tells the adapter whether the driver restarted or was taken over);
 *     a boot id drawn once per instance from the caller's random source;
 *   - the motion: the plan (up to 17 points) entered on the plan clock (10 ms plan steps),
 *     followed after missed commands, the braking law past its end, HOLD, and the interpolation
 *     law (a double-integrator reference with an acceleration clamp) at the caller's tick (any
 *     value 1 ms .. 10 ms): each 10 ms plan step is two halves of constant acceleration that
 *     reach the step target's position and velocity (one constant acceleration, the plan's own,
 *     when the target continues the reference on a constant-acceleration path, as a controller's
 *     plan and the braking law do; beyond the acceleration limit the least-squares single
 *     acceleration, clipped); one STATE per plan step with its sample_lag_ns; ticks the caller
 *     missed are skipped, not run in a burst; with no plan at start it brakes from the measured
 *     state to rest and holds.
 *
 * Typical loop (one tick of T ns; see hil_robot_sim.c for a whole program):
 *
 *     static hil_driver d;                        // once: hil_driver_init(&d, &cfg, err, sizeof err)
 *     while (robot runs) {
 *         while (a datagram arrived) hil_driver_receive(&d, buf, len, &from, now_ns());
 *         read the robot into m;                   // sampled now
 *         hil_driver_tick(&d, now_ns(), &m, &ref); // ref: servo reference for the end of this tick
 *         send ref to the servos;
 *         while ((n = hil_driver_outbox_pop(&d, out, sizeof out, &to)) > 0) sendto(to, out, n);
 *         sleep until the next tick;
 *     }
 *
 * Build: `cc -std=c99 -O2 -c hil_driver.c` (add -lm when linking). ISO mode (or -ffp-contract=off)
 * keeps the compiler from fusing multiply-adds, so the braking law gives the same bits as the
 * protocol's reference (cosim.hil.protocol.brake_step), as the tests check.
 *
 * Units: positions rad, velocities rad/s, accelerations rad/s^2, torques mN*m, times ns on the
 * caller's monotonic clock (any origin; it must never go back).
 * Thread safety: none; call every function of one instance from one thread (or under one lock).
 * Errors: functions that can fail return a negative HIL_E_* code; the ones with an err buffer
 * also write a message naming the parameter, its value and what was expected.
 */
#ifndef HIL_DRIVER_H
#define HIL_DRIVER_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* --- the wire format ------------------------------------------------------------------------ */

#define HIL_VERSION 3u            /* header version byte this library speaks */
#define HIL_HEADER_BYTES 24u      /* <4sBBHIIQ> magic, version, kind, flags, session, seq, stamp_ns */
#define HIL_TAG_BYTES 16u         /* first 16 bytes of HMAC-SHA256(key, header | payload) */
#define HIL_NONCE_BYTES 16u
#define HIL_BOOT_ID_BYTES 8u
#define HIL_KEY_BYTES 32u         /* hello key and session keys (HMAC-SHA256 outputs) */
#define HIL_MIN_PSK_BYTES 16u     /* shortest pre-shared key accepted (0 bytes: no key, see config) */
#define HIL_MAX_PSK_BYTES 64u     /* longest pre-shared key accepted */
#define HIL_N_MOTORS 5            /* R, e1, e2, W, j1 */
#define HIL_N_TORQUES 6           /* R, e1, e2, W, j1, j2 */
#define HIL_N_JOINTS 8            /* R, e1a, e1b, e2a, e2b, W, j1, j2 */
#define HIL_N_TIP 3               /* x, y, z */
#define HIL_PLAN_POINTS 17        /* most points in one COMMAND */
#define HIL_STEP_NS 10000000u     /* the plan clock's period (HELLO step_s = 0.01 s) */
#define HIL_MIN_TICK_NS 1000000u  /* the driver tick a v3 adapter accepts: 1 ms .. 10 ms */
#define HIL_MAX_TICK_NS 10000000u
#define HIL_RESTART_INTERVAL_NS 50000000u /* at most one RESTART notice per 50 ms */

/* Datagram sizes, bytes. */
#define HIL_HELLO_BYTES 140u
#define HIL_WELCOME_BYTES 88u
#define HIL_COMMAND_BYTES(n) (64u + 80u * (unsigned)(n))
#define HIL_STATE_BYTES 312u
#define HIL_BYE_BYTES 40u
#define HIL_RESTART_BYTES 52u
#define HIL_MAX_DATAGRAM_BYTES HIL_COMMAND_BYTES(HIL_PLAN_POINTS) /* 1424 */

typedef enum {
    HIL_KIND_HELLO = 1,   /* adapter -> driver */
    HIL_KIND_COMMAND = 2, /* adapter -> driver */
    HIL_KIND_STATE = 3,   /* driver -> adapter */
    HIL_KIND_BYE = 4,     /* adapter -> driver */
    HIL_KIND_WELCOME = 5, /* driver -> adapter */
    HIL_KIND_RESTART = 6  /* driver -> adapter */
} hil_kind;

/* Header flag bits. */
#define HIL_FLAG_HOLD 0x0001u        /* COMMAND: drop the plan, brake to rest with its brake_decel, hold */
#define HIL_FLAG_TRUTH_VALID 0x0002u /* STATE: q and tip are true values (a simulator) */
#define HIL_FLAG_HOLDING 0x0004u     /* STATE: no command for hold_after_ns */
#define HIL_FLAG_FAULT 0x0008u       /* STATE: the robot reports a fault; the state is still measured */
#define HIL_FLAG_RESUME 0x0010u      /* HELLO: a later session of the same run (keep the plant) */
#define HIL_FLAG_REFUSED 0x0020u     /* WELCOME: the session is refused, refuse_reason says why */

/* WELCOME refuse_reason. */
typedef enum {
    HIL_REFUSE_NONE = 0,   /* accepted */
    HIL_REFUSE_STEP_S = 1, /* the HELLO's step_s is not 0.01 */
    HIL_REFUSE_BUSY = 2,   /* the driver cannot serve now */
    HIL_REFUSE_FAULT = 3   /* the robot is in a fault */
} hil_refuse_reason;

/* Why a received datagram was dropped; the names (hil_drop_reason_name) are the protocol's
 * counter names. The AUTH ones (hil_drop_reason_is_auth) also count as auth_dropped. */
typedef enum {
    HIL_DROP_TRUNCATED = 0,       /* shorter than a header, or not its kind's size */
    HIL_DROP_BAD_MAGIC,
    HIL_DROP_BAD_VERSION,         /* not 3 (and not 1) */
    HIL_DROP_V1_DATAGRAM,         /* auth: a version-1 peer (no tag) */
    HIL_DROP_BAD_KIND,            /* an unknown kind code */
    HIL_DROP_WRONG_DIRECTION,     /* auth: a known kind this side never receives */
    HIL_DROP_BAD_POINTS,          /* COMMAND: n_points outside 1..17 */
    HIL_DROP_UNKNOWN_SESSION,     /* auth: not the current or pending session */
    HIL_DROP_BAD_TAG,             /* auth: forged, corrupted or another key */
    HIL_DROP_NON_FINITE,          /* a NaN or infinity, or brake_decel <= 0 */
    HIL_DROP_FOREIGN_ADDRESS,     /* without a key only: not from the session's peer */
    HIL_DROP_REPLAYED,            /* auth: authentic but not new, from another address */
    HIL_DROP_DUPLICATE,           /* the newest sequence number again, from the peer */
    HIL_DROP_LATE,                /* an older sequence number or an older plan, from the peer */
    HIL_DROP_STRAY,               /* authentic, not expected now */
    HIL_DROP_COUNT
} hil_drop_reason;

/* The counter name of a reason ("truncated", "bad_magic", ...); "?" for a value out of range. */
const char *hil_drop_reason_name(int reason);
/* 1 if the reason counts as auth_dropped, else 0. */
int hil_drop_reason_is_auth(int reason);

/* The common header. stamp_ns: the sender's monotonic clock when it sent. */
typedef struct {
    uint8_t version;  /* on encode: written as given (HIL_VERSION); on decode: what was read */
    uint8_t kind;     /* hil_kind */
    uint16_t flags;   /* HIL_FLAG_* */
    uint32_t session; /* nonzero */
    uint32_t seq;     /* per sender and session, 1 for the first datagram */
    uint64_t stamp_ns;
} hil_header;

typedef struct {
    double theta_rad[HIL_N_MOTORS];
    double theta_dot_rad_s[HIL_N_MOTORS];
} hil_point;

/* HELLO payload. The simulation-only fields (noise_seed, the scales, theta0_rad) are for a
 * simulator; a real robot ignores them and never moves because of theta0_rad. */
typedef struct {
    double step_s;
    int32_t noise_seed;
    double tau_noise_scale, friction_scale, backlash_scale, stiffness_scale;
    double theta0_rad[HIL_N_MOTORS];
    uint8_t nonce_a[HIL_NONCE_BYTES];
} hil_hello;

typedef struct {
    uint8_t nonce_a[HIL_NONCE_BYTES];
    uint8_t nonce_r[HIL_NONCE_BYTES]; /* zeros in a refused WELCOME */
    uint32_t tick_ns;
    uint32_t refuse_reason;           /* hil_refuse_reason */
    uint8_t boot_id[HIL_BOOT_ID_BYTES];
} hil_welcome;

typedef struct {
    uint32_t cmd_step;   /* the plan step point 0 belongs to */
    double t_s;
    uint32_t n_points;   /* 1 .. HIL_PLAN_POINTS */
    double brake_decel;  /* rad/s^2, > 0: braking past the last point */
    hil_point points[HIL_PLAN_POINTS];
} hil_command;

typedef struct {
    uint32_t cmd_seq;
    uint64_t cmd_stamp_ns;
    uint32_t tick;       /* plan steps since the session became current */
    double t_s;          /* tick * 0.01 */
    double theta_rad[HIL_N_MOTORS];
    double theta_dot_rad_s[HIL_N_MOTORS];
    double tau_mnm[HIL_N_TORQUES];
    double q_rad[HIL_N_JOINTS];
    double tip_m[HIL_N_TIP];
    uint32_t rejected, clamped;
    int32_t applied_step; /* -1 before any plan */
    uint32_t applied_point;
    uint32_t sample_lag_ns, missed_commands, interp_clamps, missed_ticks;
} hil_state;

typedef struct {
    uint8_t boot_id[HIL_BOOT_ID_BYTES];
    uint32_t seen_seq;
} hil_restart;

/* One decoded datagram: the header and the payload of its kind (BYE has none). */
typedef struct {
    hil_header header;
    union {
        hil_hello hello;
        hil_welcome welcome;
        hil_command command;
        hil_state state;
        hil_restart restart;
    } u;
} hil_message;

/* --- HMAC-SHA256 ------------------------------------------------------------------------------ */

/* out (32 bytes) = SHA-256(data). */
void hil_sha256(const uint8_t *data, size_t len, uint8_t out[32]);
/* out (32 bytes) = HMAC-SHA256(key, data); any key length (a longer key than 64 bytes is hashed). */
void hil_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *data, size_t len, uint8_t out[32]);
/* 1 if the n bytes at a and b are equal, else 0, in a time that does not depend on where they differ. */
int hil_equal_ct(const uint8_t *a, const uint8_t *b, size_t n);
/* The hello key: HMAC(psk, "MIHL v3 hello"). psk_len 0 is the empty key (no key file). */
void hil_hello_key(const uint8_t *psk, size_t psk_len, uint8_t out[HIL_KEY_BYTES]);
/* A session key: HMAC(psk, "MIHL v3 session" | session (u32 LE) | nonce_a | nonce_r). */
void hil_session_key(const uint8_t *psk, size_t psk_len, uint32_t session, const uint8_t nonce_a[HIL_NONCE_BYTES],
                     const uint8_t nonce_r[HIL_NONCE_BYTES], uint8_t out[HIL_KEY_BYTES]);

/* --- encode / decode -------------------------------------------------------------------------- */

/* Writes the datagram of h (h->kind selects the payload in msg->u; h->version is written as given)
 * tagged with key (32 bytes) into out (cap bytes). Returns its length, or HIL_E_ARG when cap is too
 * small, the kind is unknown, a COMMAND has n_points outside 1..17 or brake_decel <= 0, or a number
 * is not finite (a receiver would drop it). */
int hil_encode(const hil_message *msg, const uint8_t key[HIL_KEY_BYTES], uint8_t *out, size_t cap);

/* The checks that need no key, in the documented order: size >= header, magic, version
 * (1: V1_DATAGRAM; not `version`: BAD_VERSION), kind (unknown: BAD_KIND; not one of the bits of
 * accept_kinds (1 << kind): WRONG_DIRECTION), COMMAND n_points (BAD_POINTS), the kind's size
 * (TRUNCATED). Fills *h (also on failure, as far as it was read). Returns -1 when every check
 * passed, else the hil_drop_reason of the first that failed. */
int hil_peek_header(const uint8_t *data, size_t len, unsigned version, unsigned accept_kinds, hil_header *h);

/* The whole decode: hil_peek_header, then the tag with key (NULL: UNKNOWN_SESSION), then finite
 * numbers and brake_decel > 0 (NON_FINITE). Returns -1 and fills *msg when the datagram is valid,
 * else the hil_drop_reason of the first failed check. Never reads outside data[0..len). */
int hil_decode(const uint8_t *data, size_t len, unsigned version, unsigned accept_kinds,
               const uint8_t *key, hil_message *msg);

/* The braking law, one plan step of dt_s per motor from (theta, v) with deceleration b:
 * a = clip(-v/dt, -b, b); v' = v + a*dt (exactly 0 when |v + a*dt| <= 1e-12*max(1, |v|));
 * theta' = theta + v*dt + a*dt^2/2. In place on n motors. */
void hil_brake_step(double *theta, double *v, int n, double b, double dt_s);

/* --- the driver ------------------------------------------------------------------------------- */

#define HIL_OK 0
#define HIL_E_ARG (-1)         /* a bad argument (the message names it) */
#define HIL_E_RANDOM (-2)      /* the random source failed */
#define HIL_E_MEASUREMENT (-3) /* a measurement with a NaN or infinity where one is needed */

/* An address the caller understands (IPv4 host and UDP port, in any byte order the caller likes:
 * the library only compares addresses and hands them back). */
typedef struct {
    uint32_t host;
    uint16_t port;
} hil_addr;

/* Fills buf with n cryptographically random bytes; returns 0, or nonzero when it cannot. */
typedef int (*hil_random_fn)(void *user, uint8_t *buf, size_t n);
/* Sends one datagram (data is valid during the call only). */
typedef void (*hil_send_fn)(void *user, const uint8_t *data, size_t len, const hil_addr *to);

typedef struct {
    const uint8_t *psk;      /* the pre-shared key, copied at init; NULL/0: no key (the caller must
                                then listen on loopback only; the source address is checked too) */
    size_t psk_len;          /* 0, or HIL_MIN_PSK_BYTES .. HIL_MAX_PSK_BYTES */
    uint32_t tick_ns;        /* the control tick: HIL_MIN_TICK_NS .. HIL_MAX_TICK_NS, any value */
    double brake_decel_rad_s2; /* the driver's own braking deceleration (no plan), > 0; default 100 */
    uint64_t hold_after_ns;  /* HOLDING is set after this long without a command; default 100 ms */
    hil_random_fn random;    /* required: nonces and the boot id */
    void *random_user;
    hil_send_fn send;        /* optional: called for each datagram; NULL: use the outbox */
    void *send_user;
} hil_driver_config;

/* Per-reason drops and what the driver did, since init. */
typedef struct {
    uint32_t dropped[HIL_DROP_COUNT]; /* by hil_drop_reason */
    uint32_t auth_dropped;            /* sum over the auth reasons */
    uint32_t received;                /* datagrams passed to hil_driver_receive */
    uint32_t ticks;                   /* hil_driver_tick calls that moved the reference */
    uint32_t states_sent, welcomes_sent, restarts_sent;
    uint32_t restart_suppressed;      /* RESTART notices not sent: within 50 ms of the last */
    uint32_t hello_refused;           /* refused WELCOMEs sent */
    uint32_t pending_sessions;        /* handshakes answered with a new pending session */
    uint32_t sessions;                /* sessions that became current */
    uint32_t commands_applied;        /* plans applied at a plan step (HOLD not counted) */
    uint32_t foreign_applied;         /* of those, received from another address than the peer */
    uint32_t missed_commands;         /* plan steps that began with no new command, in a session */
    uint32_t plan_points_followed;    /* of those, a plan point was followed */
    uint32_t braking_ticks;           /* plan steps whose target came from the braking law */
    uint32_t plans_entered_late;      /* plans entered at a point > 0 */
    uint32_t interp_clamps;           /* plan steps whose reference acceleration was clamped */
    uint32_t missed_ticks;            /* ticks skipped because the caller ran late */
    uint32_t bad_measurements;        /* ticks with a non-finite measurement (no STATE sent) */
    uint32_t outbox_overflow;         /* datagrams lost because the outbox was full */
    uint32_t random_errors;           /* the random source failed (the HELLO was not answered) */
} hil_counters;

/* The robot's measurement at the start of a tick (the robot after the previous tick's motion). */
typedef struct {
    double theta_rad[HIL_N_MOTORS];
    double theta_dot_rad_s[HIL_N_MOTORS];
    double tau_mnm[HIL_N_TORQUES];
    double q_rad[HIL_N_JOINTS]; /* true joint angles, only with truth_valid (a simulator) */
    double tip_m[HIL_N_TIP];    /* true tip position, only with truth_valid */
    int truth_valid;            /* nonzero: q and tip are sent (TRUTH_VALID), else zeros are */
    int fault;                  /* nonzero: the robot reports a fault (STATE flag FAULT) */
    uint32_t rejected, clamped; /* the robot's counts of commands it rejected / clamped */
} hil_measurement;

/* The servo reference for the end of the tick. */
typedef struct {
    double theta_rad[HIL_N_MOTORS];
    double theta_dot_rad_s[HIL_N_MOTORS];
} hil_servo_ref;

/* What a session that has just become current asked for (hil_driver_take_session_start). */
typedef struct {
    uint32_t session;
    int resume;      /* the HELLO had RESUME: a simulator keeps its plant as it is */
    hil_hello hello; /* a simulator without resume restarts its plant at theta0 with these */
} hil_session_start;

#define HIL_OUTBOX_SLOTS 8
#define HIL_OUTBOX_SLOT_BYTES HIL_STATE_BYTES /* the largest datagram a driver sends */

/* Internal: one session (pending or current). */
typedef struct {
    int active;
    uint32_t session;
    hil_addr peer;
    uint8_t nonce_a[HIL_NONCE_BYTES], nonce_r[HIL_NONCE_BYTES];
    uint8_t key[HIL_KEY_BYTES];
    uint32_t out_seq, newest_rx_seq;
    int64_t newest_step; /* cmd_step of the newest command (HOLD included); -1 before any */
    hil_hello hello;
    uint16_t hello_flags;
} hil_session_slot_;

/* The driver. The caller owns it (static storage is fine); its fields are internal: use the
 * functions. A restarted robot process starts a fresh one (hil_driver_init: a new boot id). */
typedef struct {
    hil_driver_config cfg;
    uint8_t psk[HIL_MAX_PSK_BYTES];
    uint8_t hello_key[HIL_KEY_BYTES];
    uint8_t boot_id[HIL_BOOT_ID_BYTES];
    uint32_t refuse;             /* hil_refuse_reason for new HELLOs (hil_driver_set_refusal) */
    uint32_t refused_seq, restart_seq;
    int restart_sent_once;
    uint64_t restart_last_ns;
    hil_session_slot_ current, pending;
    int session_start_due;       /* hil_driver_take_session_start has something */
    hil_session_start session_start;
    /* the newest command received, not yet applied */
    int cmd_due, cmd_hold, cmd_foreign;
    uint32_t cmd_seq_rx;
    uint64_t cmd_stamp_rx;
    hil_command cmd;
    /* what the STATEs echo */
    uint32_t echo_cmd_seq;
    uint64_t echo_cmd_stamp_ns;
    uint64_t last_cmd_ns;
    int state0_due;              /* the session became current: its tick-0 STATE is due */
    int64_t step_base;           /* plan-step index of the session's tick 0 */
    int64_t last_sampled;        /* plan-step index of the newest STATE sent */
    uint32_t last_state_tick;    /* the tick field of the newest STATE sent */
    uint32_t s_missed_commands, s_interp_clamps, s_missed_ticks; /* this session's, for the STATE */
    /* the plan and its echo */
    int has_plan, start_braking;
    int has_free_decel;          /* without a plan after a HOLD: brake with that plan's brake_decel */
    double free_decel;
    hil_command plan;
    uint32_t point;              /* index applied at the last plan step (>= n_points: braking) */
    int32_t applied_step;
    double target_theta[HIL_N_MOTORS], target_vel[HIL_N_MOTORS]; /* the current step target */
    int32_t echo_prev_step, echo_cur_step; /* echo of the segment ending at seg_start / seg_end */
    uint32_t echo_prev_point, echo_cur_point;
    uint32_t echo_prev_cmd_seq, echo_cur_cmd_seq; /* the command applied for that segment */
    uint64_t echo_prev_cmd_stamp, echo_cur_cmd_stamp;
    /* the plan clock and the interpolator */
    int started;                 /* the first finite measurement has been seen */
    uint64_t origin_ns;          /* plan-clock boundaries at origin_ns + n * 10 ms */
    int64_t seg_index;           /* the current segment ends at boundary seg_index (+ origin) */
    int seg_decided;             /* the current segment's acceleration is set */
    uint64_t ref_ns;             /* the time (theta_r, v_r) belong to */
    uint64_t last_tick_ns;
    double theta_r[HIL_N_MOTORS], v_r[HIL_N_MOTORS], a_r[HIL_N_MOTORS];
    double a2_r[HIL_N_MOTORS];   /* the second half's acceleration */
    int second_half;             /* the reference is in the segment's second half */
    unsigned clamp_mask;         /* motors whose segment acceleration is the clamped fallback */
    /* the outbox */
    uint8_t box[HIL_OUTBOX_SLOTS][HIL_OUTBOX_SLOT_BYTES];
    uint16_t box_len[HIL_OUTBOX_SLOTS];
    hil_addr box_to[HIL_OUTBOX_SLOTS];
    unsigned box_head, box_count;
    hil_counters counters;
} hil_driver;

/* sizeof(hil_driver), for callers that allocate it by size (bindings). */
size_t hil_driver_size(void);

/* Fills *cfg with the defaults: no key, tick 10 ms, brake 100 rad/s^2, hold_after 100 ms, no
 * random source (set one), outbox. */
void hil_driver_config_default(hil_driver_config *cfg);

/* Starts a fresh driver in *d from *cfg (copied, the psk too): no session, no plan, a new boot id
 * (drawn here). The first hil_driver_tick anchors the plan clock and starts braking from the
 * measured state. Returns HIL_OK; HIL_E_ARG for a bad setting (err names it, its value and the
 * expected range); HIL_E_RANDOM when the random source fails. err may be NULL. */
int hil_driver_init(hil_driver *d, const hil_driver_config *cfg, char *err, size_t err_len);

/* Handles one received datagram (data[0..len), not kept) from `from` at time now_ns: checked in
 * the documented order and either dropped (counted per reason) or acted on: a HELLO is answered
 * with a WELCOME (a pending session, or a refusal), a COMMAND is kept for the next plan step (the
 * first of a pending session makes it current), a BYE ends its session; a COMMAND or BYE of a
 * session that is neither current nor pending (one of a previous process, one that ended, one
 * another session replaced) is answered with a RESTART notice (at most one per 50 ms).
 * Replies go to the outbox or the send callback. Returns -1 when the datagram was used, else the
 * hil_drop_reason it was dropped for (never fails otherwise, whatever the bytes). */
int hil_driver_receive(hil_driver *d, const uint8_t *data, size_t len, const hil_addr *from, uint64_t now_ns);

/* One control tick starting at now_ns, with *m measured at now_ns. Sends the STATE of the newest
 * plan-step boundary at or before now_ns when the session has not had it (sample_lag_ns = now_ns
 * minus that boundary), takes the plan-step decisions that fall in this tick (the newest command
 * received, else the next plan point, else braking, else hold), and writes to *out the servo
 * reference for now_ns + tick_ns. A call 1.5 ticks or more after the previous one skips the
 * missed ticks (counted, rounded to whole ticks): the reference and the plan clock follow now_ns,
 * the plan steps that passed are decided in order, and only the newest boundary gets a STATE.
 * Returns HIL_OK; HIL_E_MEASUREMENT when
 * *m has a non-finite theta or theta_dot (no STATE is sent; before the first finite measurement
 * *out is left unchanged, later the reference goes on from where it was); HIL_E_ARG for a NULL
 * pointer or a now_ns before the previous tick's. */
int hil_driver_tick(hil_driver *d, uint64_t now_ns, const hil_measurement *m, hil_servo_ref *out);

/* Takes the oldest datagram to send: copies it into buf (cap bytes, at least
 * HIL_OUTBOX_SLOT_BYTES) and its destination into *to; returns its length, 0 when the outbox is
 * empty, HIL_E_ARG when buf is too small (the datagram stays). Unused with a send callback. */
int hil_driver_outbox_pop(hil_driver *d, uint8_t *buf, size_t cap, hil_addr *to);

/* Once after each session became current: 1 and *out filled, else 0. A simulator whose session
 * did not ask to resume restarts its plant at out->hello.theta0_rad and then calls
 * hil_driver_reset_motion; a real robot ignores it (or logs it). */
int hil_driver_take_session_start(hil_driver *d, hil_session_start *out);

/* Forgets the plan and restarts the reference at the measured state *m (braking to rest at the
 * driver's deceleration, then holding), for a simulator that has just moved its plant. Returns
 * HIL_OK, or HIL_E_MEASUREMENT for a non-finite theta/theta_dot (nothing changed). */
int hil_driver_reset_motion(hil_driver *d, const hil_measurement *m);

/* What new HELLOs are answered with: HIL_REFUSE_NONE (accept), HIL_REFUSE_BUSY or
 * HIL_REFUSE_FAULT (a refused WELCOME). The current session is not affected. HIL_E_ARG for other values. */
int hil_driver_set_refusal(hil_driver *d, int reason);

/* The counters since init (a pointer into *d, valid while *d is). */
const hil_counters *hil_driver_counters(const hil_driver *d);

/* The current session id, 0 when there is none. */
uint32_t hil_driver_session(const hil_driver *d);

/* The boot id drawn at init (8 bytes, a pointer into *d). */
const uint8_t *hil_driver_boot_id(const hil_driver *d);

#ifdef __cplusplus
}
#endif
#endif /* HIL_DRIVER_H */
