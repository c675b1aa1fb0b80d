/* config.c - see config.h. */
#include "server/config.h"

#include <stdio.h>
#include <string.h>

const char *srv_strerror(int code)
{
    switch (code) {
    case SRV_OK: return "success";
    case SRV_EINVAL: return "invalid argument";
    case SRV_ENOMEM: return "out of memory";
    case SRV_EIO: return "cannot read file";
    case SRV_EPARSE: return "invalid JSON";
    case SRV_ECONFIG: return "invalid configuration";
    case SRV_ESUBJECT: return "subject failed to load";
    case SRV_EUV: return "libuv call failed";
    default: return "unknown error";
    }
}

const char *srv_log_level_name(srv_log_level l)
{
    switch (l) {
    case SRV_LOG_DEBUG: return "debug";
    case SRV_LOG_INFO: return "info";
    case SRV_LOG_WARN: return "warn";
    case SRV_LOG_ERROR: return "error";
    }
    return "?";
}

static void endpoint(srv_endpoint *e, const char *host, uint16_t port)
{
    snprintf(e->host, sizeof e->host, "%s", host);
    e->port = port;
}

void srv_config_init(srv_config *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    endpoint(&cfg->ingest, "127.0.0.1", 51001);
    cfg->ingest_buffers = 4;
    cfg->ingest_batch = 16;
    endpoint(&cfg->http, "127.0.0.1", 8080);
    snprintf(cfg->stream_path, sizeof cfg->stream_path, "/stream");
    cfg->max_clients = 64;
    endpoint(&cfg->udp_subscribe, "127.0.0.1", 51002);
    cfg->lease_s = 10;
    cfg->queue_depth = 64;
    cfg->workers = 0;
    cfg->ring_frames = 64;
    cfg->slots = 64;
    cfg->frame_timeout_ms = 20;
    cfg->demo_rate = 120;
    snprintf(cfg->demo_motion, sizeof cfg->demo_motion, "walk");
    cfg->demo_noise_mm = 0.5;
    cfg->demo_occlude = 0.02;
    cfg->log_level = SRV_LOG_INFO;
}
