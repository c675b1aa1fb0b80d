/* daemon.c - see daemon.h. (Interface first; the pipeline lands next.) */
#include "server/daemon.h"

#include <stdlib.h>
#include <string.h>

struct srv_daemon {
    uv_loop_t *loop;
    srv_config cfg;
    srv_skeleton skeleton;
    srv_output *outputs;
    void *pub_cache;
    void (*pub_cache_clear)(void *cache);
    bool closing;
};

const char *srv_version(void)
{
    return "bonecapd 0.1.0";
}

int srv_daemon_new(uv_loop_t *loop, const srv_config *cfg, const srv_daemon_opts *opts,
                   srv_daemon **out)
{
    srv_daemon *d = calloc(1, sizeof *d);
    if (!d)
        return SRV_ENOMEM;
    d->loop = loop;
    d->cfg = *cfg;
    *out = d;
    return 0;
}

int srv_daemon_add_output(srv_daemon *d, srv_output *o)
{
    if (!o || !o->ops || !o->ops->skeleton || !o->ops->frame || !o->ops->close)
        return SRV_EINVAL;
    o->next = d->outputs;
    d->outputs = o;
    return 0;
}

void srv_daemon_set_pub_cache(srv_daemon *d, void *cache, void (*clear)(void *cache))
{
    d->pub_cache = cache;
    d->pub_cache_clear = clear;
}

int srv_daemon_start(srv_daemon *d) { return SRV_EINVAL; }
void srv_daemon_close(srv_daemon *d) { d->closing = true; }
int srv_daemon_reload(srv_daemon *d) { return SRV_EINVAL; }
void srv_daemon_free(srv_daemon *d) { free(d); }
const srv_skeleton *srv_daemon_skeleton(const srv_daemon *d) { return &d->skeleton; }
const srv_config *srv_daemon_config(const srv_daemon *d) { return &d->cfg; }
uv_loop_t *srv_daemon_loop(const srv_daemon *d) { return d->loop; }
bool srv_daemon_closing(const srv_daemon *d) { return d->closing; }
json_t *srv_health_json(srv_daemon *d) { return json_object(); }
int srv_metrics_text(srv_daemon *d, srv_text *out) { return 0; }
