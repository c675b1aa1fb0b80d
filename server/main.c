/* main.c - bonecapd: parse the command line, load the config, run the
 * daemon on the default loop until SIGTERM/SIGINT, close everything, exit.
 * Exit status: 0 clean shutdown, 1 failure, 2 misuse. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "server/config.h"
#include "server/daemon.h"
#include "server/log.h"

static void usage(int err)
{
    FILE *f = err ? stderr : stdout;
    fprintf(f, "usage: bonecapd [--config FILE] [--subject FILE]... [--demo] [--version] [--help]\n"
               "  --config FILE   configuration (docs/config.md); default: built-in defaults,\n"
               "                  the same as configs/default.json. Re-read on SIGHUP.\n"
               "  --subject FILE  subject JSON to serve (repeatable); replaces the config's\n"
               "                  \"subjects\" list\n"
               "  --demo          feed the pipeline from a built-in synthetic session of the\n"
               "                  subjects instead of UDP ingest\n"
               "  --version       print the version and exit\n"
               "  --help          this text\n"
               "Signals: SIGTERM/SIGINT shut down cleanly; SIGHUP reloads config and subjects.\n");
}

/* The shipped outputs; each is an addition here and in server/output.h. */
static int add_outputs(srv_daemon *d)
{
#ifdef SRV_HAVE_HTTP_OUTPUT
    srv_output *o;
    int rc = srv_http_output_new(d, &o);
    if (rc)
        return rc;
    srv_daemon_add_output(d, o);
#endif
#ifdef SRV_HAVE_UDP_OUTPUT
    srv_output *u;
    int rc2 = srv_udp_output_new(d, &u);
    if (rc2)
        return rc2;
    srv_daemon_add_output(d, u);
#endif
    (void)d;
    return 0;
}

int main(int argc, char **argv)
{
    const char *config_path = NULL;
    const char *subjects[SRV_SUBJECTS_MAX];
    size_t nsubjects = 0;
    bool demo = false;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
            usage(0);
            return 0;
        } else if (!strcmp(a, "--version")) {
            printf("%s\n", srv_version());
            return 0;
        } else if (!strcmp(a, "--demo")) {
            demo = true;
        } else if (!strcmp(a, "--config") && i + 1 < argc) {
            config_path = argv[++i];
        } else if (!strcmp(a, "--subject") && i + 1 < argc) {
            if (nsubjects == SRV_SUBJECTS_MAX) {
                fprintf(stderr, "bonecapd: more than %d --subject files\n", SRV_SUBJECTS_MAX);
                return 2;
            }
            subjects[nsubjects++] = argv[++i];
        } else {
            fprintf(stderr, "bonecapd: %s: %s\n", a,
                    (!strcmp(a, "--config") || !strcmp(a, "--subject")) ? "needs a FILE"
                                                                        : "unknown option");
            usage(1);
            return 2;
        }
    }

    srv_config cfg;
    srv_config_init(&cfg);
    if (config_path) {
        srv_config_error err;
        if (srv_config_load(config_path, &cfg, &err)) {
            char line[600];
            srv_config_error_format(&err, line, sizeof line);
            fprintf(stderr, "bonecapd: %s\n", line);
            return 1;
        }
    }
    srv_log_set_level(cfg.log_level);
    srv_log_info("main", "%s starting%s", srv_version(), demo ? " (demo feed)" : "");

    uv_loop_t *loop = uv_default_loop();
    srv_daemon_opts opts = {
        .config_path = config_path,
        .nsubjects = nsubjects,
        .subjects = subjects,
        .demo = demo,
    };
    srv_daemon *d;
    if (srv_daemon_new(loop, &cfg, &opts, &d))
        return 1;
    int rc = add_outputs(d);
    if (rc == 0)
        rc = srv_daemon_start(d);
    if (rc) {
        srv_log_error("main", "start failed; shutting down");
        srv_daemon_close(d);
    }
    uv_run(loop, UV_RUN_DEFAULT);
    srv_daemon_free(d);
    int lc = uv_loop_close(loop);
    if (lc) {
        srv_log_error("main", "uv_loop_close: %s (a handle was left open)", uv_strerror(lc));
        return 1;
    }
    srv_log_info("main", "exit");
    return rc ? 1 : 0;
}
