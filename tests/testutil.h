/* testutil.h - helpers shared by the suites that run programs or talk to
 * loopback sockets: reading a whole file, removing a temporary folder,
 * clocks, child processes with stdout and stderr in files and a timed wait,
 * a shell command with its output captured, free ports and loopback
 * sockets. Include after <cmocka.h>: the helpers assert, and a failed
 * assertion ends the test. When server/http.h is included first, helpers
 * that open and close a WebSocket output on a test's uv loop are defined
 * too. Everything is static inline; call from the test's thread.
 * (tests/testdata.h is the data folder.) */
#ifndef BONECAP_TESTS_TESTUTIL_H
#define BONECAP_TESTS_TESTUTIL_H

#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

/* ---- files ---- */

/* Reads dir/name (name alone when dir is NULL) whole. Returns a malloc'd
 * NUL-terminated copy, its length (without the NUL) in *len when len is set. */
static inline char *tu_slurp(const char *dir, const char *name, size_t *len)
{
    char path[1024];
    if (dir)
        snprintf(path, sizeof path, "%s/%s", dir, name);
    else
        snprintf(path, sizeof path, "%s", name);
    FILE *f = fopen(path, "rb");
    if (!f)
        fail_msg("cannot open %s: %s", path, strerror(errno));
    assert_int_equal(fseek(f, 0, SEEK_END), 0);
    long n = ftell(f);
    assert_true(n >= 0);
    rewind(f);
    char *b = malloc((size_t)n + 1);
    assert_non_null(b);
    assert_int_equal(fread(b, 1, (size_t)n, f), (size_t)n);
    b[n] = 0;
    fclose(f);
    if (len)
        *len = (size_t)n;
    return b;
}

/* Fails the test, showing the file, unless dir/name contains needle. */
static inline void tu_assert_file_has(const char *dir, const char *name, const char *needle)
{
    char *e = tu_slurp(dir, name, NULL);
    if (!strstr(e, needle))
        fail_msg("%s lacks \"%s\":\n%s", name, needle, e);
    free(e);
}

/* Removes dir and everything under it (rm -rf). Returns 0 or -1, a cmocka
 * teardown's result. */
static inline int tu_remove_tree(const char *dir)
{
    char cmd[600];
    snprintf(cmd, sizeof cmd, "rm -rf %s", dir);
    return system(cmd) == 0 ? 0 : -1;
}

/* ---- clocks ---- */

static inline int64_t tu_mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static inline int64_t tu_mono_ms(void) { return tu_mono_ns() / 1000000; }

static inline int64_t tu_real_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* ---- processes ---- */

/* Writes to buf "build/NAME", or the NAME next to the folder of this test
 * binary when it runs from another build tree (make asan: build-asan/tests/
 * -> build-asan/NAME). argv0 is main's argv[0]. */
static inline void tu_find_binary(char *buf, size_t size, const char *argv0, const char *name)
{
    const char *slash = strrchr(argv0, '/');
    if (slash && slash - argv0 > 6 && !strncmp(slash - 6, "/tests", 6))
        snprintf(buf, size, "%.*s/%s", (int)(slash - 6 - argv0), argv0, name);
    else
        snprintf(buf, size, "build/%s", name);
}

/* Starts argv[0] with argv, its stdout and stderr written to the files
 * dir/PREFIXout and dir/PREFIXerr (created or truncated; prefix "ws." gives
 * ws.out, "" gives out). Returns the child's pid. */
static inline pid_t tu_spawn(char *const argv[], const char *dir, const char *prefix)
{
    char out[512], err[512];
    snprintf(out, sizeof out, "%s/%sout", dir, prefix);
    snprintf(err, sizeof err, "%s/%serr", dir, prefix);
    pid_t pid = fork();
    assert_true(pid >= 0);
    if (pid == 0) {
        int o = open(out, O_WRONLY | O_CREAT | O_TRUNC, 0644);
        int e = open(err, O_WRONLY | O_CREAT | O_TRUNC, 0644);
        if (o < 0 || e < 0)
            _exit(126);
        dup2(o, 1);
        dup2(e, 2);
        execv(argv[0], argv);
        _exit(127);
    }
    return pid;
}

/* Waits up to timeout_ms for pid. Returns its exit status (128 + the signal
 * when one ended it), or -1 after killing it at the timeout. */
static inline int tu_wait(pid_t pid, int timeout_ms)
{
    int64_t end = tu_mono_ms() + timeout_ms;
    int st;
    while (waitpid(pid, &st, WNOHANG) != pid) {
        if (tu_mono_ms() > end) {
            kill(pid, SIGKILL);
            waitpid(pid, &st, 0);
            return -1;
        }
        usleep(5000);
    }
    return WIFEXITED(st) ? WEXITSTATUS(st) : 128 + WTERMSIG(st);
}

/* Runs a shell command line with stdout and stderr captured into dir/out and
 * dir/err. Returns its exit status (128 when a signal ended it). */
static inline int tu_run(const char *cmd, const char *dir)
{
    char line[2048];
    snprintf(line, sizeof line, "%s >%s/out 2>%s/err", cmd, dir, dir);
    int rc = system(line);
    assert_true(rc != -1);
    return WIFEXITED(rc) ? WEXITSTATUS(rc) : 128;
}

/* ---- loopback sockets ---- */

static inline struct sockaddr_in tu_loopback(int port)
{
    struct sockaddr_in a;
    memset(&a, 0, sizeof a);
    a.sin_family = AF_INET;
    a.sin_port = htons((uint16_t)port);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    return a;
}

/* A socket of type (SOCK_DGRAM, SOCK_STREAM) bound to an ephemeral loopback
 * port, written to *port. */
static inline int tu_bind(int type, int *port)
{
    int fd = socket(AF_INET, type, 0);
    assert_true(fd >= 0);
    struct sockaddr_in a = tu_loopback(0);
    assert_int_equal(bind(fd, (struct sockaddr *)&a, sizeof a), 0);
    socklen_t sl = sizeof a;
    assert_int_equal(getsockname(fd, (struct sockaddr *)&a, &sl), 0);
    *port = ntohs(a.sin_port);
    return fd;
}

/* A loopback port of type that was free a moment ago, for a child to bind. */
static inline int tu_free_port(int type)
{
    int port;
    close(tu_bind(type, &port));
    return port;
}

/* A non-blocking TCP connection to the loopback port; rcvbuf, when nonzero,
 * is set as SO_RCVBUF before connecting (the window follows it). */
static inline int tu_tcp_connect(int port, int rcvbuf)
{
    int fd = socket(AF_INET, SOCK_STREAM, 0);
    assert_true(fd >= 0);
    if (rcvbuf)
        setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof rcvbuf);
    struct sockaddr_in a = tu_loopback(port);
    assert_int_equal(connect(fd, (struct sockaddr *)&a, sizeof a), 0);
    fcntl(fd, F_SETFL, O_NONBLOCK);
    return fd;
}

/* Sends all len bytes on a (non-blocking) socket, retrying on EAGAIN and
 * EINTR. Returns 0, or -1 at the first other error (the peer may have
 * closed). */
static inline int tu_send_all(int fd, const void *data, size_t len)
{
    const uint8_t *p = data;
    while (len) {
        ssize_t n = send(fd, p, len, MSG_NOSIGNAL);
        if (n < 0 && (errno == EAGAIN || errno == EINTR))
            continue;
        if (n <= 0)
            return -1;
        p += n;
        len -= (size_t)n;
    }
    return 0;
}

#endif

/* ---- a WebSocket output on the test's loop (with server/http.h) ---- */
#if defined(BONECAP_SERVER_HTTP_H) && !defined(BONECAP_TESTS_TESTUTIL_WS)
#define BONECAP_TESTS_TESTUTIL_WS

/* Opens a WebSocket output without a daemon on an ephemeral loopback port
 * (hc->addr.port is set to 0; hc and hooks are borrowed). Writes the output
 * and its HTTP server; returns the port. */
static inline int tu_ws_open(uv_loop_t *loop, srv_http_config *hc, const srv_http_hooks *hooks,
                             srv_output **out, srv_http **http)
{
    hc->addr.port = 0;
    assert_int_equal(srv_ws_output_open(loop, hc, hooks, NULL, out), 0);
    *http = srv_ws_output_http(*out);
    int port = srv_http_port(*http);
    assert_true(port > 0);
    return port;
}

static inline void tu_output_closed_cb(srv_output *o) { (void)o; }

/* Closes out, runs the loop until nothing is left and closes the loop. */
static inline void tu_ws_close(uv_loop_t *loop, srv_output *out)
{
    out->ops->close(out, tu_output_closed_cb);
    assert_int_equal(uv_run(loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(uv_loop_close(loop), 0);
}

#endif
