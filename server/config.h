/* config.h - bonecapd configuration: defaults, JSON loading, validation.
 * Every key is documented for users in docs/config.md.
 *
 * A srv_config is plain data the caller owns (no pointers inside), so it
 * can be copied by assignment; it is validated once by srv_config_load or
 * srv_config_check and passed down. No globals. Any thread may call these
 * functions on its own srv_config; they never log or exit.
 */
#ifndef BONECAP_SERVER_CONFIG_H
#define BONECAP_SERVER_CONFIG_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define SRV_OK 0
#define SRV_EINVAL -1 /* bad argument or invalid value */
#define SRV_ENOMEM -2
#define SRV_EIO -3      /* file could not be read */
#define SRV_EPARSE -4   /* not valid JSON */
#define SRV_ECONFIG -5  /* valid JSON, invalid configuration */
#define SRV_ESUBJECT -6 /* a subject file failed to load */
#define SRV_EUV -7      /* a libuv call failed */

const char *srv_strerror(int code);

#define SRV_HOST_MAX 64
#define SRV_PATH_MAX 256
#define SRV_SUBJECTS_MAX 32
#define SRV_TARGETS_MAX 16

typedef enum srv_log_level {
    SRV_LOG_DEBUG = 0,
    SRV_LOG_INFO = 1,
    SRV_LOG_WARN = 2,
    SRV_LOG_ERROR = 3
} srv_log_level;

typedef struct srv_endpoint {
    char host[SRV_HOST_MAX]; /* numeric IPv4 or IPv6 address */
    uint16_t port;           /* 1..65535 */
} srv_endpoint;

/* A static UDP subscriber: frames are sent there without a subscribe
 * datagram. options is the query-string form the dynamic subscribers send
 * ("format=binary&units=mm"), "" for the defaults. */
typedef struct srv_udp_target {
    srv_endpoint addr;
    char options[256];
} srv_udp_target;

typedef struct srv_config {
    /* "ingest" */
    srv_endpoint ingest;   /* UDP address marker frames arrive on */
    size_t ingest_buffers; /* receive buffers in the pool (each 64 KiB x batch) */
    size_t ingest_batch;   /* datagrams per recvmmsg call */
    /* "http" */
    srv_endpoint http;    /* HTTP + WebSocket listener */
    char stream_path[64]; /* WebSocket stream path, "/stream" */
    size_t max_clients;   /* WebSocket subscribers at once */
    /* "udp_out" */
    srv_endpoint udp_subscribe; /* where subscribe datagrams arrive */
    double lease_s;             /* dynamic subscriber lease, seconds */
    size_t ntargets;
    srv_udp_target targets[SRV_TARGETS_MAX];
    /* "subscribers" */
    size_t queue_depth; /* frames queued per subscriber before drop-oldest */
    /* "subjects": subject JSON files, loaded at start and on SIGHUP */
    size_t nsubjects;
    char subjects[SRV_SUBJECTS_MAX][SRV_PATH_MAX];
    /* "pipeline" */
    size_t workers;          /* solver threads; 0 = one per core, at most subjects */
    size_t ring_frames;      /* work/result ring capacity per worker (power of two) */
    size_t slots;            /* frames in flight (slot pool size) */
    double frame_timeout_ms; /* a frame is published with missing subjects after this */
    /* "demo" */
    double demo_rate;     /* Hz of the --demo feed */
    char demo_motion[16]; /* "walk", "run", "twist", "rom" */
    double demo_noise_mm;
    double demo_occlude;
    /* "filter": {"oneeuro": {...}}, the filtered stream's One Euro filter
     * (solver/oneeuro.h; docs/config.md); applied again on SIGHUP */
    double filter_min_cutoff_hz;     /* position cut-off at rest, Hz */
    double filter_beta;              /* Hz per mm/s */
    double filter_d_cutoff_hz;       /* speed estimates' cut-off, Hz */
    double filter_rot_min_cutoff_hz; /* rotation cut-off at rest, Hz */
    double filter_rot_beta;          /* Hz per deg/s */
    double filter_max_dt_s;          /* a longer step between frames resets */
    /* "log" */
    srv_log_level log_level;
} srv_config;

/* Error of a load: file and position for syntax errors, JSON path of the key
 * for invalid values ("$.ingest.port"), and why. */
typedef struct srv_config_error {
    char source[SRV_PATH_MAX];
    int line, column; /* 1-based; 0 when the error is not syntax */
    char path[128];   /* "$.http.port"; "" for syntax errors */
    char msg[200];
} srv_config_error;

/* Fills the documented defaults (the same values as configs/default.json,
 * subjects: ["configs/models/pig_fullbody.json"], relative to the working
 * directory). */
void srv_config_init(srv_config *cfg);

/* Parses JSON text buf[0..len) over the defaults already in *cfg: keys
 * present replace them; unknown keys are errors. source names the text in
 * errors. *cfg is written only on success. Returns SRV_OK, SRV_EPARSE
 * (err has line:column) or SRV_ECONFIG (err has the path and why). */
int srv_config_parse(const char *buf, size_t len, const char *source, srv_config *cfg,
                     srv_config_error *err);

/* Reads the file and srv_config_parse()s it. Relative subject paths in the
 * file are kept as written (relative to the working directory).
 * Returns as srv_config_parse, or SRV_EIO (err->msg has strerror). */
int srv_config_load(const char *path, srv_config *cfg, srv_config_error *err);

/* Checks ranges and cross-field rules of a filled config (also run by
 * parse). Returns SRV_OK or SRV_ECONFIG with err naming the key. */
int srv_config_check(const srv_config *cfg, srv_config_error *err);

/* "debug", "info", "warn", "error". */
const char *srv_log_level_name(srv_log_level l);

/* Formats an error as one line "FILE:LINE:COL: msg" or "FILE: $.path: msg"
 * into buf. */
void srv_config_error_format(const srv_config_error *err, char *buf, size_t size);

/* Reads a whole file. On success *buf is malloc'd (NUL-terminated, not
 * counted in *len; free with free()). On failure returns SRV_EIO or
 * SRV_ENOMEM and writes "PATH: reason" into why. Any thread. */
int srv_file_read(const char *path, char **buf, size_t *len, char *why, size_t why_size);

#endif
