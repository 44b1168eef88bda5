/* hil_driver.c: the robot side of the HIL protocol v3 (see hil_driver.h for the API and the
 * loop it expects; docs/hil-protocol.md for the protocol). ISO C99, libc only, no heap. */
#include "hil_driver.h"

#include <math.h>
#include <string.h>

/* ============================================================================================
 * SHA-256 (FIPS 180-4) and HMAC (RFC 2104)
 * ========================================================================================== */

typedef struct {
    uint32_t h[8];
    uint64_t bytes;
    uint8_t block[64];
    size_t used;
} sha256_ctx;

static const uint32_t K256[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u, 0xab1c5ed5u,
    0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu, 0x9bdc06a7u, 0xc19bf174u,
    0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu, 0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau,
    0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u, 0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u,
    0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu, 0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u,
    0xa2bfe8a1u, 0xa81a664bu, 0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u,
    0x19a4c116u, 0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u, 0xc67178f2u};

#define ROR32(x, n) (((x) >> (n)) | ((x) << (32 - (n))))

static void sha256_block(sha256_ctx *c, const uint8_t *p) {
    uint32_t w[64], a, b, cc, d, e, f, g, h;
    int i;
    for (i = 0; i < 16; i++)
        w[i] = (uint32_t)p[4 * i] << 24 | (uint32_t)p[4 * i + 1] << 16 | (uint32_t)p[4 * i + 2] << 8 | p[4 * i + 3];
    for (i = 16; i < 64; i++) {
        uint32_t s0 = ROR32(w[i - 15], 7) ^ ROR32(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = ROR32(w[i - 2], 17) ^ ROR32(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    a = c->h[0]; b = c->h[1]; cc = c->h[2]; d = c->h[3]; e = c->h[4]; f = c->h[5]; g = c->h[6]; h = c->h[7];
    for (i = 0; i < 64; i++) {
        uint32_t t1 = h + (ROR32(e, 6) ^ ROR32(e, 11) ^ ROR32(e, 25)) + ((e & f) ^ (~e & g)) + K256[i] + w[i];
        uint32_t t2 = (ROR32(a, 2) ^ ROR32(a, 13) ^ ROR32(a, 22)) + ((a & b) ^ (a & cc) ^ (b & cc));
        h = g; g = f; f = e; e = d + t1; d = cc; cc = b; b = a; a = t1 + t2;
    }
    c->h[0] += a; c->h[1] += b; c->h[2] += cc; c->h[3] += d;
    c->h[4] += e; c->h[5] += f; c->h[6] += g; c->h[7] += h;
}

static void sha256_init(sha256_ctx *c) {
    static const uint32_t h0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(c->h, h0, sizeof h0);
    c->bytes = 0;
    c->used = 0;
}

static void sha256_update(sha256_ctx *c, const uint8_t *p, size_t n) {
    c->bytes += n;
    while (n > 0) {
        size_t take = 64 - c->used;
        if (take > n) take = n;
        memcpy(c->block + c->used, p, take);
        c->used += take;
        p += take;
        n -= take;
        if (c->used == 64) {
            sha256_block(c, c->block);
            c->used = 0;
        }
    }
}

static void sha256_final(sha256_ctx *c, uint8_t out[32]) {
    uint64_t bits = c->bytes * 8u;
    uint8_t pad = 0x80, zero = 0, len[8];
    int i;
    sha256_update(c, &pad, 1);
    while (c->used != 56) sha256_update(c, &zero, 1);
    for (i = 0; i < 8; i++) len[i] = (uint8_t)(bits >> (56 - 8 * i));
    sha256_update(c, len, 8);
    for (i = 0; i < 8; i++) {
        out[4 * i] = (uint8_t)(c->h[i] >> 24);
        out[4 * i + 1] = (uint8_t)(c->h[i] >> 16);
        out[4 * i + 2] = (uint8_t)(c->h[i] >> 8);
        out[4 * i + 3] = (uint8_t)c->h[i];
    }
}

void hil_sha256(const uint8_t *data, size_t len, uint8_t out[32]) {
    sha256_ctx c;
    sha256_init(&c);
    sha256_update(&c, data, len);
    sha256_final(&c, out);
}

/* HMAC over the concatenation of up to three pieces (the key derivations need that). */
static void hmac3(const uint8_t *key, size_t key_len, const uint8_t *p1, size_t n1, const uint8_t *p2, size_t n2,
                  const uint8_t *p3, size_t n3, uint8_t out[32]) {
    uint8_t k[64], pad[64], inner[32];
    sha256_ctx c;
    int i;
    memset(k, 0, sizeof k);
    if (key_len > 64) hil_sha256(key, key_len, k);
    else if (key_len > 0) memcpy(k, key, key_len);
    for (i = 0; i < 64; i++) pad[i] = (uint8_t)(k[i] ^ 0x36u);
    sha256_init(&c);
    sha256_update(&c, pad, 64);
    if (n1) sha256_update(&c, p1, n1);
    if (n2) sha256_update(&c, p2, n2);
    if (n3) sha256_update(&c, p3, n3);
    sha256_final(&c, inner);
    for (i = 0; i < 64; i++) pad[i] = (uint8_t)(k[i] ^ 0x5cu);
    sha256_init(&c);
    sha256_update(&c, pad, 64);
    sha256_update(&c, inner, 32);
    sha256_final(&c, out);
}

void hil_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *data, size_t len, uint8_t out[32]) {
    hmac3(key, key_len, data, len, NULL, 0, NULL, 0, out);
}

int hil_equal_ct(const uint8_t *a, const uint8_t *b, size_t n) {
    volatile uint8_t diff = 0; /* volatile: the compiler must not stop at the first difference */
    size_t i;
    for (i = 0; i < n; i++) diff |= (uint8_t)(a[i] ^ b[i]);
    return diff == 0;
}

void hil_hello_key(const uint8_t *psk, size_t psk_len, uint8_t out[HIL_KEY_BYTES]) {
    static const char label[] = "MIHL v3 hello";
    hmac3(psk, psk_len, (const uint8_t *)label, sizeof label - 1, NULL, 0, NULL, 0, out);
}

void hil_session_key(const uint8_t *psk, size_t psk_len, uint32_t session, const uint8_t nonce_a[HIL_NONCE_BYTES],
                     const uint8_t nonce_r[HIL_NONCE_BYTES], uint8_t out[HIL_KEY_BYTES]) {
    static const char label[] = "MIHL v3 session";
    uint8_t msg[sizeof label - 1 + 4 + 2 * HIL_NONCE_BYTES];
    size_t n = sizeof label - 1;
    memcpy(msg, label, n);
    msg[n] = (uint8_t)session;
    msg[n + 1] = (uint8_t)(session >> 8);
    msg[n + 2] = (uint8_t)(session >> 16);
    msg[n + 3] = (uint8_t)(session >> 24);
    memcpy(msg + n + 4, nonce_a, HIL_NONCE_BYTES);
    memcpy(msg + n + 4 + HIL_NONCE_BYTES, nonce_r, HIL_NONCE_BYTES);
    hmac3(psk, psk_len, msg, sizeof msg, NULL, 0, NULL, 0, out);
}

/* ============================================================================================
 * Little-endian fields (byte by byte: the same bytes on any host)
 * ========================================================================================== */

static void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put_u32(uint8_t *p, uint32_t v) {
    int i;
    for (i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i));
}
static void put_u64(uint8_t *p, uint64_t v) {
    int i;
    for (i = 0; i < 8; i++) p[i] = (uint8_t)(v >> (8 * i));
}
static void put_f64(uint8_t *p, double v) {
    uint64_t u;
    memcpy(&u, &v, 8);
    put_u64(p, u);
}
static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static uint32_t get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static uint64_t get_u64(const uint8_t *p) { return (uint64_t)get_u32(p) | (uint64_t)get_u32(p + 4) << 32; }
static double get_f64(const uint8_t *p) {
    uint64_t u = get_u64(p);
    double v;
    memcpy(&v, &u, 8);
    return v;
}

static int all_finite(const double *v, int n) {
    int i;
    for (i = 0; i < n; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* ============================================================================================
 * Encode / decode
 * ========================================================================================== */

static const char *const DROP_NAMES[HIL_DROP_COUNT] = {
    "truncated", "bad_magic", "bad_version", "v1_datagram", "bad_kind", "wrong_direction", "bad_points",
    "unknown_session", "bad_tag", "non_finite", "foreign_address", "replayed", "duplicate", "late", "stray"};

const char *hil_drop_reason_name(int reason) {
    return reason >= 0 && reason < HIL_DROP_COUNT ? DROP_NAMES[reason] : "?";
}

int hil_drop_reason_is_auth(int reason) {
    return reason == HIL_DROP_V1_DATAGRAM || reason == HIL_DROP_WRONG_DIRECTION ||
           reason == HIL_DROP_UNKNOWN_SESSION || reason == HIL_DROP_BAD_TAG || reason == HIL_DROP_REPLAYED;
}

/* The datagram size of a fixed-size kind; 0 for COMMAND (it depends on n_points) and unknown kinds. */
static size_t fixed_size(unsigned kind) {
    switch (kind) {
    case HIL_KIND_HELLO: return HIL_HELLO_BYTES;
    case HIL_KIND_STATE: return HIL_STATE_BYTES;
    case HIL_KIND_BYE: return HIL_BYE_BYTES;
    case HIL_KIND_WELCOME: return HIL_WELCOME_BYTES;
    case HIL_KIND_RESTART: return HIL_RESTART_BYTES;
    default: return 0;
    }
}

static size_t put_points(uint8_t *p, const double *v, int n) {
    int i;
    for (i = 0; i < n; i++) put_f64(p + 8 * i, v[i]);
    return (size_t)(8 * n);
}

static void get_points(const uint8_t *p, double *v, int n) {
    int i;
    for (i = 0; i < n; i++) v[i] = get_f64(p + 8 * i);
}

int hil_encode(const hil_message *msg, const uint8_t key[HIL_KEY_BYTES], uint8_t *out, size_t cap) {
    const hil_header *h;
    uint8_t *p;
    size_t size;
    unsigned j;
    uint8_t mac[32];
    if (msg == NULL || key == NULL || out == NULL) return HIL_E_ARG;
    h = &msg->header;
    if (h->kind == HIL_KIND_COMMAND) {
        const hil_command *c = &msg->u.command;
        if (c->n_points < 1 || c->n_points > HIL_PLAN_POINTS) return HIL_E_ARG;
        if (!isfinite(c->brake_decel) || !(c->brake_decel > 0) || !isfinite(c->t_s)) return HIL_E_ARG;
        for (j = 0; j < c->n_points; j++)
            if (!all_finite(c->points[j].theta_rad, HIL_N_MOTORS) ||
                !all_finite(c->points[j].theta_dot_rad_s, HIL_N_MOTORS))
                return HIL_E_ARG;
        size = HIL_COMMAND_BYTES(c->n_points);
    } else {
        size = fixed_size(h->kind);
        if (size == 0) return HIL_E_ARG;
    }
    if (cap < size) return HIL_E_ARG;
    memcpy(out, "MIHL", 4);
    out[4] = h->version;
    out[5] = h->kind;
    put_u16(out + 6, h->flags);
    put_u32(out + 8, h->session);
    put_u32(out + 12, h->seq);
    put_u64(out + 16, h->stamp_ns);
    p = out + HIL_HEADER_BYTES;
    switch (h->kind) {
    case HIL_KIND_HELLO: {
        const hil_hello *m = &msg->u.hello;
        double scales[4];
        scales[0] = m->tau_noise_scale; scales[1] = m->friction_scale;
        scales[2] = m->backlash_scale; scales[3] = m->stiffness_scale;
        if (!isfinite(m->step_s) || !all_finite(scales, 4) || !all_finite(m->theta0_rad, HIL_N_MOTORS))
            return HIL_E_ARG;
        put_f64(p, m->step_s);
        put_u32(p + 8, (uint32_t)m->noise_seed);
        put_points(p + 12, scales, 4);
        put_points(p + 44, m->theta0_rad, HIL_N_MOTORS);
        memcpy(p + 84, m->nonce_a, HIL_NONCE_BYTES);
        break;
    }
    case HIL_KIND_WELCOME: {
        const hil_welcome *m = &msg->u.welcome;
        memcpy(p, m->nonce_a, HIL_NONCE_BYTES);
        memcpy(p + 16, m->nonce_r, HIL_NONCE_BYTES);
        put_u32(p + 32, m->tick_ns);
        put_u32(p + 36, m->refuse_reason);
        memcpy(p + 40, m->boot_id, HIL_BOOT_ID_BYTES);
        break;
    }
    case HIL_KIND_COMMAND: {
        const hil_command *m = &msg->u.command;
        put_u32(p, m->cmd_step);
        put_f64(p + 4, m->t_s);
        put_u32(p + 12, m->n_points);
        put_f64(p + 16, m->brake_decel);
        for (j = 0; j < m->n_points; j++) {
            uint8_t *q = p + 24 + 80 * j;
            put_points(q, m->points[j].theta_rad, HIL_N_MOTORS);
            put_points(q + 40, m->points[j].theta_dot_rad_s, HIL_N_MOTORS);
        }
        break;
    }
    case HIL_KIND_STATE: {
        const hil_state *m = &msg->u.state;
        if (!isfinite(m->t_s) || !all_finite(m->theta_rad, HIL_N_MOTORS) ||
            !all_finite(m->theta_dot_rad_s, HIL_N_MOTORS) || !all_finite(m->tau_mnm, HIL_N_TORQUES) ||
            !all_finite(m->q_rad, HIL_N_JOINTS) || !all_finite(m->tip_m, HIL_N_TIP))
            return HIL_E_ARG;
        put_u32(p, m->cmd_seq);
        put_u64(p + 4, m->cmd_stamp_ns);
        put_u32(p + 12, m->tick);
        put_f64(p + 16, m->t_s);
        p += 24;
        p += put_points(p, m->theta_rad, HIL_N_MOTORS);
        p += put_points(p, m->theta_dot_rad_s, HIL_N_MOTORS);
        p += put_points(p, m->tau_mnm, HIL_N_TORQUES);
        p += put_points(p, m->q_rad, HIL_N_JOINTS);
        p += put_points(p, m->tip_m, HIL_N_TIP);
        put_u32(p, m->rejected);
        put_u32(p + 4, m->clamped);
        put_u32(p + 8, (uint32_t)m->applied_step);
        put_u32(p + 12, m->applied_point);
        put_u32(p + 16, m->sample_lag_ns);
        put_u32(p + 20, m->missed_commands);
        put_u32(p + 24, m->interp_clamps);
        put_u32(p + 28, m->missed_ticks);
        break;
    }
    case HIL_KIND_RESTART:
        memcpy(p, msg->u.restart.boot_id, HIL_BOOT_ID_BYTES);
        put_u32(p + 8, msg->u.restart.seen_seq);
        break;
    default: /* BYE: no payload */
        break;
    }
    hil_hmac_sha256(key, HIL_KEY_BYTES, out, size - HIL_TAG_BYTES, mac);
    memcpy(out + size - HIL_TAG_BYTES, mac, HIL_TAG_BYTES);
    return (int)size;
}

int hil_peek_header(const uint8_t *data, size_t len, unsigned version, unsigned accept_kinds, hil_header *h) {
    size_t expected;
    memset(h, 0, sizeof *h);
    if (data == NULL || len < HIL_HEADER_BYTES) return HIL_DROP_TRUNCATED;
    h->version = data[4];
    h->kind = data[5];
    h->flags = get_u16(data + 6);
    h->session = get_u32(data + 8);
    h->seq = get_u32(data + 12);
    h->stamp_ns = get_u64(data + 16);
    if (memcmp(data, "MIHL", 4) != 0) return HIL_DROP_BAD_MAGIC;
    if (h->version == 1) return HIL_DROP_V1_DATAGRAM;
    if (h->version != version) return HIL_DROP_BAD_VERSION;
    if (h->kind < HIL_KIND_HELLO || h->kind > HIL_KIND_RESTART) return HIL_DROP_BAD_KIND;
    if (!(accept_kinds & (1u << h->kind))) return HIL_DROP_WRONG_DIRECTION;
    if (h->kind == HIL_KIND_COMMAND) {
        uint32_t n;
        if (len < HIL_HEADER_BYTES + 24) return HIL_DROP_TRUNCATED;
        n = get_u32(data + HIL_HEADER_BYTES + 12);
        if (n < 1 || n > HIL_PLAN_POINTS) return HIL_DROP_BAD_POINTS;
        expected = HIL_COMMAND_BYTES(n);
    } else {
        expected = fixed_size(h->kind);
    }
    if (len != expected) return HIL_DROP_TRUNCATED;
    return -1;
}

/* Parses the payload of a size-checked, authentic datagram; NON_FINITE or -1. */
static int parse_payload(const uint8_t *data, hil_message *msg) {
    const uint8_t *p = data + HIL_HEADER_BYTES;
    unsigned j;
    switch (msg->header.kind) {
    case HIL_KIND_HELLO: {
        hil_hello *m = &msg->u.hello;
        double scales[4];
        m->step_s = get_f64(p);
        m->noise_seed = (int32_t)get_u32(p + 8);
        get_points(p + 12, scales, 4);
        m->tau_noise_scale = scales[0]; m->friction_scale = scales[1];
        m->backlash_scale = scales[2]; m->stiffness_scale = scales[3];
        get_points(p + 44, m->theta0_rad, HIL_N_MOTORS);
        memcpy(m->nonce_a, p + 84, HIL_NONCE_BYTES);
        if (!isfinite(m->step_s) || !all_finite(scales, 4) || !all_finite(m->theta0_rad, HIL_N_MOTORS))
            return HIL_DROP_NON_FINITE;
        return -1;
    }
    case HIL_KIND_WELCOME: {
        hil_welcome *m = &msg->u.welcome;
        memcpy(m->nonce_a, p, HIL_NONCE_BYTES);
        memcpy(m->nonce_r, p + 16, HIL_NONCE_BYTES);
        m->tick_ns = get_u32(p + 32);
        m->refuse_reason = get_u32(p + 36);
        memcpy(m->boot_id, p + 40, HIL_BOOT_ID_BYTES);
        return -1;
    }
    case HIL_KIND_COMMAND: {
        hil_command *m = &msg->u.command;
        m->cmd_step = get_u32(p);
        m->t_s = get_f64(p + 4);
        m->n_points = get_u32(p + 12);
        m->brake_decel = get_f64(p + 16);
        if (!isfinite(m->t_s) || !isfinite(m->brake_decel)) return HIL_DROP_NON_FINITE;
        if (!(m->brake_decel > 0)) return HIL_DROP_NON_FINITE;
        for (j = 0; j < m->n_points; j++) {
            get_points(p + 24 + 80 * j, m->points[j].theta_rad, HIL_N_MOTORS);
            get_points(p + 64 + 80 * j, m->points[j].theta_dot_rad_s, HIL_N_MOTORS);
            if (!all_finite(m->points[j].theta_rad, HIL_N_MOTORS) ||
                !all_finite(m->points[j].theta_dot_rad_s, HIL_N_MOTORS))
                return HIL_DROP_NON_FINITE;
        }
        return -1;
    }
    case HIL_KIND_STATE: {
        hil_state *m = &msg->u.state;
        m->cmd_seq = get_u32(p);
        m->cmd_stamp_ns = get_u64(p + 4);
        m->tick = get_u32(p + 12);
        m->t_s = get_f64(p + 16);
        p += 24;
        get_points(p, m->theta_rad, HIL_N_MOTORS); p += 8 * HIL_N_MOTORS;
        get_points(p, m->theta_dot_rad_s, HIL_N_MOTORS); p += 8 * HIL_N_MOTORS;
        get_points(p, m->tau_mnm, HIL_N_TORQUES); p += 8 * HIL_N_TORQUES;
        get_points(p, m->q_rad, HIL_N_JOINTS); p += 8 * HIL_N_JOINTS;
        get_points(p, m->tip_m, HIL_N_TIP); p += 8 * HIL_N_TIP;
        m->rejected = get_u32(p);
        m->clamped = get_u32(p + 4);
        m->applied_step = (int32_t)get_u32(p + 8);
        m->applied_point = get_u32(p + 12);
        m->sample_lag_ns = get_u32(p + 16);
        m->missed_commands = get_u32(p + 20);
        m->interp_clamps = get_u32(p + 24);
        m->missed_ticks = get_u32(p + 28);
        if (!isfinite(m->t_s) || !all_finite(m->theta_rad, HIL_N_MOTORS) ||
            !all_finite(m->theta_dot_rad_s, HIL_N_MOTORS) || !all_finite(m->tau_mnm, HIL_N_TORQUES) ||
            !all_finite(m->q_rad, HIL_N_JOINTS) || !all_finite(m->tip_m, HIL_N_TIP))
            return HIL_DROP_NON_FINITE;
        return -1;
    }
    case HIL_KIND_RESTART:
        memcpy(msg->u.restart.boot_id, p, HIL_BOOT_ID_BYTES);
        msg->u.restart.seen_seq = get_u32(p + 8);
        return -1;
    default:
        return -1;
    }
}

static int tag_ok(const uint8_t *data, size_t len, const uint8_t *key) {
    uint8_t mac[32];
    hil_hmac_sha256(key, HIL_KEY_BYTES, data, len - HIL_TAG_BYTES, mac);
    return hil_equal_ct(mac, data + len - HIL_TAG_BYTES, HIL_TAG_BYTES);
}

int hil_decode(const uint8_t *data, size_t len, unsigned version, unsigned accept_kinds, const uint8_t *key,
               hil_message *msg) {
    int r = hil_peek_header(data, len, version, accept_kinds, &msg->header);
    if (r >= 0) return r;
    if (key == NULL) return HIL_DROP_UNKNOWN_SESSION;
    if (!tag_ok(data, len, key)) return HIL_DROP_BAD_TAG;
    return parse_payload(data, msg);
}

void hil_brake_step(double *theta, double *v, int n, double b, double dt_s) {
    int i;
    for (i = 0; i < n; i++) {
        /* the same operations in the same order as cosim.hil.protocol.brake_step: equal bits */
        double a = -v[i] / dt_s, v_new, vmax;
        if (-b > a) a = -b;
        if (b < a) a = b;
        v_new = v[i] + a * dt_s;
        vmax = fabs(v[i]);
        if (!(vmax > 1.0)) vmax = 1.0;
        if (fabs(v_new) <= 1e-12 * vmax) v_new = 0.0;
        theta[i] = theta[i] + v[i] * dt_s + 0.5 * a * dt_s * dt_s;
        v[i] = v_new;
    }
}

/* ============================================================================================
 * The driver: configuration, outbox
 * ========================================================================================== */

#define DRIVER_ACCEPTS ((1u << HIL_KIND_HELLO) | (1u << HIL_KIND_COMMAND) | (1u << HIL_KIND_BYE))
#define STEP_S 0.01
/* A reference acceleration within this share above the limit is rounding, not a clamp: a plan at
 * exactly its limit must not count as clamped (the emulator's tolerance too). */
#define CLAMP_SLACK 1e-6

size_t hil_driver_size(void) { return sizeof(hil_driver); }

void hil_driver_config_default(hil_driver_config *cfg) {
    memset(cfg, 0, sizeof *cfg);
    cfg->tick_ns = HIL_STEP_NS;
    cfg->brake_decel_rad_s2 = 100.0;
    cfg->hold_after_ns = 100000000u;
}

static void set_err(char *err, size_t n, const char *msg, const char *detail) {
    size_t used;
    if (err == NULL || n == 0) return;
    err[0] = '\0';
    strncat(err, msg, n - 1);
    used = strlen(err);
    if (detail != NULL && used < n - 1) strncat(err, detail, n - 1 - used);
}

/* A decimal number for an error message (no printf in a library meant for small targets). */
static const char *dec_u64(uint64_t v, char buf[24]) {
    char *p = buf + 23;
    *p = '\0';
    do {
        *--p = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    return p;
}

int hil_driver_init(hil_driver *d, const hil_driver_config *cfg, char *err, size_t err_len) {
    char num[24];
    if (d == NULL || cfg == NULL) {
        set_err(err, err_len, "hil_driver_init: expected a driver and a config, got NULL", NULL);
        return HIL_E_ARG;
    }
    if (cfg->tick_ns < HIL_MIN_TICK_NS || cfg->tick_ns > HIL_MAX_TICK_NS) {
        set_err(err, err_len, "tick_ns: expected 1000000 .. 10000000 ns (1 ms .. 10 ms), got ",
                dec_u64(cfg->tick_ns, num));
        return HIL_E_ARG;
    }
    if (!isfinite(cfg->brake_decel_rad_s2) || !(cfg->brake_decel_rad_s2 > 0)) {
        set_err(err, err_len, "brake_decel_rad_s2: expected a finite deceleration > 0 rad/s^2", NULL);
        return HIL_E_ARG;
    }
    if (cfg->psk_len != 0 &&
        (cfg->psk == NULL || cfg->psk_len < HIL_MIN_PSK_BYTES || cfg->psk_len > HIL_MAX_PSK_BYTES)) {
        set_err(err, err_len, "psk_len: expected 0 (no key) or 16 .. 64 bytes with a psk, got ",
                dec_u64(cfg->psk_len, num));
        return HIL_E_ARG;
    }
    if (cfg->random == NULL) {
        set_err(err, err_len, "random: expected a random source (nonces, boot id), got NULL", NULL);
        return HIL_E_ARG;
    }
    memset(d, 0, sizeof *d);
    d->cfg = *cfg;
    if (cfg->psk_len) memcpy(d->psk, cfg->psk, cfg->psk_len);
    d->cfg.psk = NULL; /* the copy in d->psk is the one used */
    hil_hello_key(d->psk, d->cfg.psk_len, d->hello_key);
    if (cfg->random(cfg->random_user, d->boot_id, HIL_BOOT_ID_BYTES) != 0) {
        set_err(err, err_len, "random: the random source failed to give the boot id", NULL);
        memset(d, 0, sizeof *d);
        return HIL_E_RANDOM;
    }
    d->applied_step = -1;
    d->echo_prev_step = d->echo_cur_step = -1;
    d->last_sampled = -1;
    set_err(err, err_len, "", NULL);
    return HIL_OK;
}

static void emit(hil_driver *d, const uint8_t *data, size_t len, const hil_addr *to) {
    unsigned slot;
    if (d->cfg.send != NULL) {
        d->cfg.send(d->cfg.send_user, data, len, to);
        return;
    }
    if (d->box_count == HIL_OUTBOX_SLOTS) { /* full: the oldest goes (the newest state matters most) */
        d->box_head = (d->box_head + 1) % HIL_OUTBOX_SLOTS;
        d->box_count--;
        d->counters.outbox_overflow++;
    }
    slot = (d->box_head + d->box_count) % HIL_OUTBOX_SLOTS;
    memcpy(d->box[slot], data, len);
    d->box_len[slot] = (uint16_t)len;
    d->box_to[slot] = *to;
    d->box_count++;
}

int hil_driver_outbox_pop(hil_driver *d, uint8_t *buf, size_t cap, hil_addr *to) {
    unsigned slot;
    int len;
    if (d == NULL || buf == NULL || to == NULL) return HIL_E_ARG;
    if (d->box_count == 0) return 0;
    slot = d->box_head;
    if (cap < d->box_len[slot]) return HIL_E_ARG;
    len = d->box_len[slot];
    memcpy(buf, d->box[slot], (size_t)len);
    *to = d->box_to[slot];
    d->box_head = (d->box_head + 1) % HIL_OUTBOX_SLOTS;
    d->box_count--;
    return len;
}

/* Encode and emit one datagram (the driver only builds valid ones; a failure would be a bug in
 * the caller's measurement, checked before). */
static int send_msg(hil_driver *d, const hil_message *m, const uint8_t *key, const hil_addr *to) {
    uint8_t buf[HIL_OUTBOX_SLOT_BYTES];
    int n = hil_encode(m, key, buf, sizeof buf);
    if (n > 0) emit(d, buf, (size_t)n, to);
    return n;
}

/* ============================================================================================
 * The driver: sessions
 * ========================================================================================== */

static int same_addr(const hil_addr *a, const hil_addr *b) { return a->host == b->host && a->port == b->port; }

static void drop(hil_driver *d, int reason) {
    d->counters.dropped[reason]++;
    if (hil_drop_reason_is_auth(reason)) d->counters.auth_dropped++;
}

static void send_welcome(hil_driver *d, hil_session_slot_ *s, uint64_t now_ns) {
    hil_message m;
    memset(&m, 0, sizeof m);
    m.header.version = HIL_VERSION;
    m.header.kind = HIL_KIND_WELCOME;
    m.header.session = s->session;
    m.header.seq = ++s->out_seq;
    m.header.stamp_ns = now_ns;
    memcpy(m.u.welcome.nonce_a, s->nonce_a, HIL_NONCE_BYTES);
    memcpy(m.u.welcome.nonce_r, s->nonce_r, HIL_NONCE_BYTES);
    m.u.welcome.tick_ns = d->cfg.tick_ns;
    memcpy(m.u.welcome.boot_id, d->boot_id, HIL_BOOT_ID_BYTES);
    if (send_msg(d, &m, d->hello_key, &s->peer) > 0) d->counters.welcomes_sent++;
}

static void send_refusal(hil_driver *d, const hil_header *h, const hil_hello *hello, uint32_t reason,
                         const hil_addr *to, uint64_t now_ns) {
    hil_message m;
    memset(&m, 0, sizeof m);
    m.header.version = HIL_VERSION;
    m.header.kind = HIL_KIND_WELCOME;
    m.header.flags = HIL_FLAG_REFUSED;
    m.header.session = h->session;
    m.header.seq = ++d->refused_seq; /* one counter for every refusal: each has a new seq */
    m.header.stamp_ns = now_ns;
    memcpy(m.u.welcome.nonce_a, hello->nonce_a, HIL_NONCE_BYTES);
    m.u.welcome.tick_ns = d->cfg.tick_ns;
    m.u.welcome.refuse_reason = reason;
    memcpy(m.u.welcome.boot_id, d->boot_id, HIL_BOOT_ID_BYTES);
    if (send_msg(d, &m, d->hello_key, to) > 0) d->counters.hello_refused++;
}

static void send_restart(hil_driver *d, const hil_header *h, const hil_addr *to, uint64_t now_ns) {
    hil_message m;
    if (d->restart_sent_once && now_ns - d->restart_last_ns < HIL_RESTART_INTERVAL_NS) {
        d->counters.restart_suppressed++;
        return;
    }
    memset(&m, 0, sizeof m);
    m.header.version = HIL_VERSION;
    m.header.kind = HIL_KIND_RESTART;
    m.header.session = h->session;
    m.header.seq = ++d->restart_seq;
    m.header.stamp_ns = now_ns;
    memcpy(m.u.restart.boot_id, d->boot_id, HIL_BOOT_ID_BYTES);
    m.u.restart.seen_seq = h->seq;
    if (send_msg(d, &m, d->hello_key, to) > 0) d->counters.restarts_sent++;
    d->restart_sent_once = 1;
    d->restart_last_ns = now_ns;
}

static int on_hello(hil_driver *d, const hil_message *msg, const hil_addr *from, uint64_t now_ns) {
    const hil_hello *hello = &msg->u.hello;
    uint32_t sid = msg->header.session;
    hil_session_slot_ *slots[2];
    hil_session_slot_ *s;
    int i;
    slots[0] = &d->pending;
    slots[1] = &d->current;
    for (i = 0; i < 2; i++) {
        s = slots[i];
        if (!s->active || s->session != sid) continue;
        /* the adapter resending its HELLO: the same WELCOME again (new seq), nothing else */
        if (memcmp(s->nonce_a, hello->nonce_a, HIL_NONCE_BYTES) == 0 && same_addr(&s->peer, from)) {
            send_welcome(d, s, now_ns);
            return -1;
        }
        /* the same session id with another nonce, or its HELLO from elsewhere: an adapter never
         * does that; a recording might */
        drop(d, HIL_DROP_REPLAYED);
        return HIL_DROP_REPLAYED;
    }
    if (fabs(hello->step_s - STEP_S) > 1e-9 * STEP_S) {
        send_refusal(d, &msg->header, hello, HIL_REFUSE_STEP_S, from, now_ns);
        return -1;
    }
    if (d->refuse != HIL_REFUSE_NONE) {
        send_refusal(d, &msg->header, hello, d->refuse, from, now_ns);
        return -1;
    }
    s = &d->pending;
    memset(s, 0, sizeof *s); /* only the latest pending session is kept */
    if (d->cfg.random(d->cfg.random_user, s->nonce_r, HIL_NONCE_BYTES) != 0) {
        d->counters.random_errors++;
        return -1; /* unanswered: the adapter resends */
    }
    s->active = 1;
    s->session = sid;
    s->peer = *from;
    memcpy(s->nonce_a, hello->nonce_a, HIL_NONCE_BYTES);
    hil_session_key(d->psk, d->cfg.psk_len, sid, s->nonce_a, s->nonce_r, s->key);
    s->newest_step = -1;
    s->hello = *hello;
    s->hello_flags = msg->header.flags;
    d->counters.pending_sessions++;
    send_welcome(d, s, now_ns);
    return -1;
}

/* The pending session becomes current (its first authentic COMMAND). */
static void promote(hil_driver *d, uint64_t now_ns) {
    d->current = d->pending; /* the previous session ends: its datagrams are unknown_session now */
    memset(&d->pending, 0, sizeof d->pending);
    d->counters.sessions++;
    d->session_start_due = 1;
    d->session_start.session = d->current.session;
    d->session_start.resume = (d->current.hello_flags & HIL_FLAG_RESUME) != 0;
    d->session_start.hello = d->current.hello;
    d->state0_due = 1;
    d->echo_cmd_seq = d->echo_prev_cmd_seq = d->echo_cur_cmd_seq = 0; /* none of this session's applied yet */
    d->echo_cmd_stamp_ns = d->echo_prev_cmd_stamp = d->echo_cur_cmd_stamp = 0;
    d->s_missed_commands = d->s_interp_clamps = d->s_missed_ticks = 0;
    d->last_cmd_ns = now_ns;
}

static int on_session_datagram(hil_driver *d, const uint8_t *data, size_t len, const hil_header *h,
                               const hil_addr *from, uint64_t now_ns) {
    hil_session_slot_ *s = NULL;
    hil_message msg;
    int is_pending = 0, r, foreign;
    if (d->current.active && d->current.session == h->session) s = &d->current;
    else if (d->pending.active && d->pending.session == h->session) { s = &d->pending; is_pending = 1; }
    if (s == NULL) {
        drop(d, HIL_DROP_UNKNOWN_SESSION);
        /* this instance restarted, or another session took the robot over: the boot id tells which */
        send_restart(d, h, from, now_ns);
        return HIL_DROP_UNKNOWN_SESSION;
    }
    msg.header = *h;
    if (!tag_ok(data, len, s->key)) { drop(d, HIL_DROP_BAD_TAG); return HIL_DROP_BAD_TAG; }
    r = parse_payload(data, &msg);
    if (r >= 0) { drop(d, r); return r; }
    foreign = !same_addr(from, &s->peer);
    if (foreign && d->cfg.psk_len == 0) { drop(d, HIL_DROP_FOREIGN_ADDRESS); return HIL_DROP_FOREIGN_ADDRESS; }
    if (h->seq <= s->newest_rx_seq) {
        r = foreign ? HIL_DROP_REPLAYED : (h->seq == s->newest_rx_seq ? HIL_DROP_DUPLICATE : HIL_DROP_LATE);
        drop(d, r);
        return r;
    }
    if (h->kind == HIL_KIND_BYE) {
        s->newest_rx_seq = h->seq;
        /* the robot goes on along its plan and brakes past its end; only the STATEs stop */
        s->active = 0;
        if (!is_pending) d->state0_due = 0;
        return -1;
    }
    if ((int64_t)msg.u.command.cmd_step < s->newest_step) { drop(d, HIL_DROP_LATE); return HIL_DROP_LATE; }
    s->newest_rx_seq = h->seq;
    s->newest_step = msg.u.command.cmd_step;
    if (is_pending) promote(d, now_ns);
    d->cmd = msg.u.command;
    d->cmd_due = 1;
    d->cmd_hold = (h->flags & HIL_FLAG_HOLD) != 0;
    d->cmd_foreign = foreign;
    d->cmd_seq_rx = h->seq;
    d->cmd_stamp_rx = h->stamp_ns;
    d->last_cmd_ns = now_ns;
    return -1;
}

int hil_driver_receive(hil_driver *d, const uint8_t *data, size_t len, const hil_addr *from, uint64_t now_ns) {
    hil_header h;
    hil_message msg;
    int r;
    if (d == NULL || from == NULL) return HIL_DROP_TRUNCATED;
    d->counters.received++;
    r = hil_peek_header(data, len, HIL_VERSION, DRIVER_ACCEPTS, &h);
    if (r >= 0) { drop(d, r); return r; }
    if (h.kind != HIL_KIND_HELLO) return on_session_datagram(d, data, len, &h, from, now_ns);
    r = hil_decode(data, len, HIL_VERSION, DRIVER_ACCEPTS, d->hello_key, &msg);
    if (r >= 0) { drop(d, r); return r; }
    return on_hello(d, &msg, from, now_ns);
}

int hil_driver_take_session_start(hil_driver *d, hil_session_start *out) {
    if (d == NULL || out == NULL || !d->session_start_due) return 0;
    *out = d->session_start;
    d->session_start_due = 0;
    return 1;
}

int hil_driver_set_refusal(hil_driver *d, int reason) {
    if (d == NULL || (reason != HIL_REFUSE_NONE && reason != HIL_REFUSE_BUSY && reason != HIL_REFUSE_FAULT))
        return HIL_E_ARG;
    d->refuse = (uint32_t)reason;
    return HIL_OK;
}

const hil_counters *hil_driver_counters(const hil_driver *d) { return &d->counters; }
uint32_t hil_driver_session(const hil_driver *d) { return d->current.active ? d->current.session : 0; }
const uint8_t *hil_driver_boot_id(const hil_driver *d) { return d->boot_id; }

/* ============================================================================================
 * The driver: plan steps, the interpolator, STATEs
 * ========================================================================================== */

static uint64_t boundary_ns(const hil_driver *d, int64_t n) { return d->origin_ns + (uint64_t)n * HIL_STEP_NS; }

/* The deceleration a driver without a plan brakes with: the last plan's after a HOLD, else its own. */
static double free_decel(const hil_driver *d) {
    return d->has_free_decel ? d->free_decel : d->cfg.brake_decel_rad_s2;
}

/* The plan-step decision at a boundary (the v2 law): the newest command, else the next point of
 * the plan, else the braking law past its end; without a plan (a new driver, or after HOLD),
 * brake to rest (a hold once at rest): HOLD never stops a moving robot dead. Sets the step target
 * and the echo. */
static void decide_target(hil_driver *d) {
    int in_session = d->current.active;
    if (d->cmd_due) {
        const hil_command *c = &d->cmd;
        uint32_t entry = 0;
        d->cmd_due = 0;
        d->echo_cmd_seq = d->cmd_seq_rx;
        d->echo_cmd_stamp_ns = d->cmd_stamp_rx;
        if (d->cmd_hold) { /* forget the plan and brake to rest with its brake_decel; the echo stays */
            if (d->has_plan) {
                d->free_decel = d->plan.brake_decel;
                d->has_free_decel = 1;
            }
            d->has_plan = 0;
            hil_brake_step(d->target_theta, d->target_vel, HIL_N_MOTORS, free_decel(d), STEP_S);
            return;
        }
        if (d->has_plan) {
            int64_t e = (int64_t)d->applied_step + (int64_t)d->point + 1 - (int64_t)c->cmd_step;
            entry = e > 0 ? (uint32_t)e : 0;
        }
        d->plan = *c;
        d->has_plan = 1;
        d->point = entry;
        d->applied_step = (int32_t)c->cmd_step;
        if (entry < c->n_points) {
            memcpy(d->target_theta, c->points[entry].theta_rad, sizeof d->target_theta);
            memcpy(d->target_vel, c->points[entry].theta_dot_rad_s, sizeof d->target_vel);
        } else { /* the whole plan lies behind the plan clock: brake on from the last target */
            hil_brake_step(d->target_theta, d->target_vel, HIL_N_MOTORS, c->brake_decel, STEP_S);
            d->counters.braking_ticks++;
        }
        if (entry) d->counters.plans_entered_late++;
        d->counters.commands_applied++;
        if (d->cmd_foreign) d->counters.foreign_applied++;
        return;
    }
    if (in_session) {
        d->counters.missed_commands++;
        d->s_missed_commands++;
    }
    if (!d->has_plan) {
        hil_brake_step(d->target_theta, d->target_vel, HIL_N_MOTORS, free_decel(d), STEP_S);
        return;
    }
    d->point++;
    if (d->point < d->plan.n_points) {
        memcpy(d->target_theta, d->plan.points[d->point].theta_rad, sizeof d->target_theta);
        memcpy(d->target_vel, d->plan.points[d->point].theta_dot_rad_s, sizeof d->target_vel);
        if (in_session) d->counters.plan_points_followed++;
    } else {
        hil_brake_step(d->target_theta, d->target_vel, HIL_N_MOTORS, d->plan.brake_decel, STEP_S);
        d->counters.braking_ticks++;
    }
}

static double clip(double a, double a_max) { return a > a_max ? a_max : (a < -a_max ? -a_max : a); }

/* Decide the segment that ends at boundary seg_index + 1 and start it: the step target, the echo,
 * and the reference's accelerations toward the target, per motor (T = 10 ms, h = T/2):
 *
 * - a constant acceleration in each half of the segment, the pair that brings the reference from
 *   (theta_r, v_r) to the step target (theta*, v*) in position and velocity, when both are within
 *   +-a_max (a_max: the plan's brake_decel, or the driver's own without a plan):
 *   S = (v* - v_r)/h, P = 2 (theta* - theta_r - v_r T)/h^2, a1 = (P - S)/2, a2 = (3S - P)/2;
 * - else (a clamp) one acceleration for the whole segment, the one that minimises
 *   (theta_end - theta*)^2 + (T (v_end - v*))^2, clipped to +-a_max:
 *   a = -(e_theta + 2 T e_v) / (2.5 T^2), e_theta = theta_r + v_r T - theta*, e_v = v_r - v*.
 *
 * On a target that continues the reference on a constant-acceleration path (a controller's plan,
 * the braking law) a1 = a2 = 2 (theta* - theta_r - v_r T)/T^2, the path's own acceleration: the
 * planned motion is reproduced exactly. A single acceleration reaching the position only would
 * carry a velocity error (a HOLD while moving, a plan from a measured state, a plan entered late)
 * on with its sign flipped at every boundary for ever; the pair removes it at the next point, and
 * the least-squares fallback converges with bounded acceleration from further off. The same law
 * as the emulator's (cosim.hil.robot_session.segment_accels). */
static void start_segment(hil_driver *d) {
    const double T = STEP_S, h = 0.5 * STEP_S;
    double a_max, counted;
    int i;
    d->seg_index++;
    decide_target(d);
    d->echo_prev_step = d->echo_cur_step;
    d->echo_prev_point = d->echo_cur_point;
    d->echo_prev_cmd_seq = d->echo_cur_cmd_seq;
    d->echo_prev_cmd_stamp = d->echo_cur_cmd_stamp;
    d->echo_cur_step = d->applied_step;
    d->echo_cur_point = d->point;
    d->echo_cur_cmd_seq = d->echo_cmd_seq;
    d->echo_cur_cmd_stamp = d->echo_cmd_stamp_ns;
    a_max = d->has_plan ? d->plan.brake_decel : free_decel(d);
    counted = a_max * (1.0 + CLAMP_SLACK);
    d->clamp_mask = 0;
    d->second_half = 0;
    for (i = 0; i < HIL_N_MOTORS; i++) {
        double S = (d->target_vel[i] - d->v_r[i]) / h;
        double P = 2.0 * (d->target_theta[i] - d->theta_r[i] - d->v_r[i] * T) / (h * h);
        double a1 = (P - S) / 2.0, a2 = (3.0 * S - P) / 2.0;
        if (fabs(a1) > counted || fabs(a2) > counted) {
            double e_theta = d->theta_r[i] + d->v_r[i] * T - d->target_theta[i];
            double e_v = d->v_r[i] - d->target_vel[i];
            a1 = a2 = -(e_theta + 2.0 * T * e_v) / (2.5 * T * T);
            d->clamp_mask |= 1u << i;
        }
        d->a_r[i] = clip(a1, a_max);
        d->a2_r[i] = clip(a2, a_max);
    }
    if (d->clamp_mask) { /* counted per plan step, as the emulator counts them */
        d->counters.interp_clamps++;
        if (d->current.active) d->s_interp_clamps++;
    }
}

/* At the middle of the segment: the second half's accelerations. */
static void start_second_half(hil_driver *d) {
    memcpy(d->a_r, d->a2_r, sizeof d->a_r);
    d->second_half = 1;
}

/* At the end of the segment: a motor whose accelerations were not clamped has reached its step
 * target exactly (up to rounding, which is removed here so that a hold is exactly at rest). */
static void end_segment(hil_driver *d) {
    int i;
    for (i = 0; i < HIL_N_MOTORS; i++) {
        if (d->clamp_mask & (1u << i)) continue;
        d->theta_r[i] = d->target_theta[i];
        d->v_r[i] = d->target_vel[i];
    }
}

/* Moves the reference from ref_ns to t_end_ns, starting each segment at its boundary and its
 * second half at its middle. Returns 1 if a clamped acceleration acted on some part of it. */
static int advance_reference(hil_driver *d, uint64_t t_end_ns) {
    int clamped = 0;
    while (d->ref_ns < t_end_ns) {
        uint64_t seg_end, mid, stop;
        double dt;
        int i;
        if (d->ref_ns >= boundary_ns(d, d->seg_index)) start_segment(d);
        seg_end = boundary_ns(d, d->seg_index);
        mid = seg_end - HIL_STEP_NS / 2;
        if (!d->second_half && d->ref_ns >= mid) start_second_half(d);
        stop = d->second_half ? seg_end : mid;
        if (stop > t_end_ns) stop = t_end_ns;
        dt = (double)(stop - d->ref_ns) * 1e-9;
        for (i = 0; i < HIL_N_MOTORS; i++) {
            d->theta_r[i] = d->theta_r[i] + d->v_r[i] * dt + 0.5 * d->a_r[i] * dt * dt;
            d->v_r[i] = d->v_r[i] + d->a_r[i] * dt;
        }
        clamped |= d->clamp_mask != 0;
        d->ref_ns = stop;
        if (stop == seg_end) end_segment(d);
    }
    return clamped;
}

static int measurement_finite(const hil_measurement *m) {
    return all_finite(m->theta_rad, HIL_N_MOTORS) && all_finite(m->theta_dot_rad_s, HIL_N_MOTORS);
}

static int measurement_sendable(const hil_measurement *m) {
    return measurement_finite(m) && all_finite(m->tau_mnm, HIL_N_TORQUES) &&
           (!m->truth_valid || (all_finite(m->q_rad, HIL_N_JOINTS) && all_finite(m->tip_m, HIL_N_TIP)));
}

/* The reference restarts at the measured state; the target brakes from it to rest. */
static void start_from(hil_driver *d, const hil_measurement *m) {
    memcpy(d->theta_r, m->theta_rad, sizeof d->theta_r);
    memcpy(d->v_r, m->theta_dot_rad_s, sizeof d->v_r);
    memset(d->a_r, 0, sizeof d->a_r);
    memcpy(d->target_theta, m->theta_rad, sizeof d->target_theta);
    memcpy(d->target_vel, m->theta_dot_rad_s, sizeof d->target_vel);
    d->has_plan = 0;
    d->has_free_decel = 0;
    d->applied_step = -1;
    d->point = 0;
    d->echo_prev_step = d->echo_cur_step = -1;
    d->echo_prev_point = d->echo_cur_point = 0;
}

int hil_driver_reset_motion(hil_driver *d, const hil_measurement *m) {
    if (d == NULL || m == NULL) return HIL_E_ARG;
    if (!measurement_finite(m)) return HIL_E_MEASUREMENT;
    start_from(d, m);
    if (d->started) { /* a segment starts at once, from the new state: the plan clock restarts */
        d->origin_ns = d->ref_ns;
        d->seg_index = 0;
        d->last_sampled = -1;
        /* within a session its STATEs' tick goes on counting from the newest one sent */
        if (d->current.active && !d->state0_due) d->step_base = -(int64_t)d->last_state_tick - 1;
    }
    return HIL_OK;
}

/* The echo a STATE carries: the plan point, and the command it came from, of one segment. */
typedef struct {
    int32_t step;
    uint32_t point, cmd_seq;
    uint64_t cmd_stamp_ns;
} echo_;

static void send_state(hil_driver *d, uint64_t now_ns, const hil_measurement *m, int64_t boundary, const echo_ *e) {
    hil_message msg;
    hil_state *s = &msg.u.state;
    int64_t lag = (int64_t)(now_ns - boundary_ns(d, boundary));
    memset(&msg, 0, sizeof msg);
    msg.header.version = HIL_VERSION;
    msg.header.kind = HIL_KIND_STATE;
    msg.header.session = d->current.session;
    msg.header.seq = ++d->current.out_seq;
    msg.header.stamp_ns = now_ns;
    msg.header.flags = (uint16_t)((m->truth_valid ? HIL_FLAG_TRUTH_VALID : 0) | (m->fault ? HIL_FLAG_FAULT : 0) |
                                  (now_ns > d->last_cmd_ns && now_ns - d->last_cmd_ns > d->cfg.hold_after_ns
                                       ? HIL_FLAG_HOLDING : 0));
    s->cmd_seq = e->cmd_seq;
    s->cmd_stamp_ns = e->cmd_stamp_ns;
    s->tick = (uint32_t)(boundary - d->step_base);
    s->t_s = (double)s->tick * STEP_S;
    memcpy(s->theta_rad, m->theta_rad, sizeof s->theta_rad);
    memcpy(s->theta_dot_rad_s, m->theta_dot_rad_s, sizeof s->theta_dot_rad_s);
    memcpy(s->tau_mnm, m->tau_mnm, sizeof s->tau_mnm);
    if (m->truth_valid) {
        memcpy(s->q_rad, m->q_rad, sizeof s->q_rad);
        memcpy(s->tip_m, m->tip_m, sizeof s->tip_m);
    }
    s->rejected = m->rejected;
    s->clamped = m->clamped;
    s->applied_step = e->step;
    s->applied_point = e->point;
    s->sample_lag_ns = lag < 0 ? 0u : (lag > 0xFFFFFFFFll ? 0xFFFFFFFFu : (uint32_t)lag);
    s->missed_commands = d->s_missed_commands;
    s->interp_clamps = d->s_interp_clamps;
    s->missed_ticks = d->s_missed_ticks;
    d->last_state_tick = s->tick;
    if (send_msg(d, &msg, d->current.key, &d->current.peer) > 0) d->counters.states_sent++;
}

/* The STATE of the newest boundary at or before now_ns, if the session has not had it. */
static void sample(hil_driver *d, uint64_t now_ns, const hil_measurement *m, int sendable) {
    int64_t latest;
    echo_ e;
    if (!d->current.active || now_ns < d->origin_ns) return;
    latest = (int64_t)((now_ns - d->origin_ns) / HIL_STEP_NS);
    if (d->state0_due) {
        d->state0_due = 0;
        if (!d->has_plan) { /* nothing to keep: the plan clock starts with the session, echo -1 */
            d->origin_ns = d->ref_ns;
            d->seg_index = 0;
            d->applied_step = -1;
            d->point = 0;
            d->echo_prev_step = d->echo_cur_step = -1;
            d->echo_prev_point = d->echo_cur_point = 0;
            latest = 0;
        }
        d->step_base = latest;
        d->last_sampled = latest - 1;
    }
    if (latest <= d->last_sampled) return;
    if (latest == d->seg_index && d->ref_ns >= boundary_ns(d, d->seg_index)) {
        e.step = d->echo_cur_step;
        e.point = d->echo_cur_point;
        e.cmd_seq = d->echo_cur_cmd_seq;
        e.cmd_stamp_ns = d->echo_cur_cmd_stamp;
    } else if (latest == d->seg_index - 1) {
        e.step = d->echo_prev_step;
        e.point = d->echo_prev_point;
        e.cmd_seq = d->echo_prev_cmd_seq;
        e.cmd_stamp_ns = d->echo_prev_cmd_stamp;
    } else {
        return; /* a caller ahead of its own reference (an early tick): sampled at the next one */
    }
    d->last_sampled = latest;
    if (sendable) send_state(d, now_ns, m, latest, &e); /* else this plan step has no STATE */
}

int hil_driver_tick(hil_driver *d, uint64_t now_ns, const hil_measurement *m, hil_servo_ref *out) {
    uint64_t tau;
    int sendable;
    if (d == NULL || m == NULL || out == NULL) return HIL_E_ARG;
    tau = d->cfg.tick_ns;
    if (!d->started) {
        if (!measurement_finite(m)) {
            d->counters.bad_measurements++;
            return HIL_E_MEASUREMENT;
        }
        /* no plan at start: the plan clock starts now, the target brakes from the measured state */
        start_from(d, m);
        d->started = 1;
        d->origin_ns = now_ns;
        d->seg_index = 0;
        d->ref_ns = now_ns;
        d->last_tick_ns = now_ns;
    } else {
        if (now_ns < d->last_tick_ns) return HIL_E_ARG;
        if (now_ns - d->last_tick_ns >= tau + tau / 2) { /* the caller ran late: skip, do not burst */
            uint32_t skipped = (uint32_t)((now_ns - d->last_tick_ns + tau / 2) / tau) - 1u;
            d->counters.missed_ticks += skipped;
            if (d->current.active) d->s_missed_ticks += skipped;
        }
        d->last_tick_ns = now_ns;
        advance_reference(d, now_ns); /* plan steps that passed meanwhile are decided in order */
    }
    sendable = measurement_sendable(m);
    if (!sendable) d->counters.bad_measurements++;
    sample(d, now_ns, m, sendable);
    (void)advance_reference(d, now_ns + tau);
    d->counters.ticks++;
    memcpy(out->theta_rad, d->theta_r, sizeof out->theta_rad);
    memcpy(out->theta_dot_rad_s, d->v_r, sizeof out->theta_dot_rad_s);
    return sendable ? HIL_OK : HIL_E_MEASUREMENT;
}
