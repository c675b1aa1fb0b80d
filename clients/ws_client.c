/* ws_client.c - poll-based WebSocket client over a non-blocking TCP socket.
 *
 * DESIGN. The socket is non-blocking from the start; every wait is a poll()
 * bounded by the caller's timeout, so a dead server never hangs a client and
 * a signal (Ctrl-C in `bonecap tail`) interrupts the wait with EINTR. The
 * HTTP upgrade is done by hand: the answer is read up to the blank line, and
 * any bytes the server sent after it (a first frame in the same segment) are
 * kept and fed to wslay before the socket is read again. wslay assembles
 * messages; each complete text/binary message is copied into a small FIFO
 * so that one wslay_event_recv() call that yields several messages loses
 * none of them. */
#include <errno.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>
#include <fcntl.h>

#include <openssl/evp.h>
#include <wslay/wslay.h>

#include "clients/ws_client.h"

#define WS_GUID "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
#define WS_MAX_HEADER 16384
#define WS_MAX_MSG (64u << 20)

typedef struct ws_qmsg {
    int opcode;
    uint8_t *data;
    size_t len;
} ws_qmsg;

struct cli_ws {
    int fd;
    wslay_event_context_ptr ctx;
    uint8_t *pre; /* bytes received after the HTTP header, fed to wslay first */
    size_t npre, opre;
    ws_qmsg *q; /* FIFO of complete messages: q[qhead .. qhead+qlen) mod qcap */
    size_t qcap, qhead, qlen;
    uint8_t *cur; /* data of the message last handed out */
    bool eof, nomem;
    int sys_errno;
    uint16_t close_status;
};

const char *cli_ws_strerror(int code)
{
    switch (code) {
    case CLI_WS_OK: return "ok";
    case CLI_WS_ESYS: return "system error";
    case CLI_WS_EHANDSHAKE: return "WebSocket handshake failed";
    case CLI_WS_EPROTO: return "WebSocket protocol error";
    case CLI_WS_ECLOSED: return "connection closed";
    case CLI_WS_ETIMEDOUT: return "timed out";
    case CLI_WS_EINTR: return "interrupted";
    case CLI_WS_ENOMEM: return "out of memory";
    default: return "unknown error";
    }
}

static int64_t now_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000 + ts.tv_nsec / 1000000;
}

/* Milliseconds left until deadline (-1 deadline: forever). */
static int left_ms(int64_t deadline)
{
    if (deadline < 0)
        return -1;
    int64_t d = deadline - now_ms();
    return d < 0 ? 0 : (int)d;
}

static void seterr(char *err, size_t size, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
static void seterr(char *err, size_t size, const char *fmt, ...)
{
    if (!err || !size)
        return;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err, size, fmt, ap);
    va_end(ap);
}

void cli_ws_accept_key(const char *key, char out[29])
{
    unsigned char md[EVP_MAX_MD_SIZE];
    unsigned int mdlen = 0;
    char buf[128];
    int n = snprintf(buf, sizeof buf, "%s%s", key, WS_GUID);
    if (n < 0 || (size_t)n >= sizeof buf ||
        !EVP_Digest(buf, (size_t)n, md, &mdlen, EVP_sha1(), NULL)) {
        out[0] = 0;
        return;
    }
    EVP_EncodeBlock((unsigned char *)out, md, (int)mdlen);
}

/* ---- wslay callbacks ---- */

static ssize_t recv_cb(wslay_event_context_ptr ctx, uint8_t *buf, size_t len, int flags,
                       void *user_data)
{
    cli_ws *ws = user_data;
    if (ws->opre < ws->npre) {
        size_t n = ws->npre - ws->opre;
        if (n > len)
            n = len;
        memcpy(buf, ws->pre + ws->opre, n);
        ws->opre += n;
        return (ssize_t)n;
    }
    ssize_t r;
    do
        r = recv(ws->fd, buf, len, 0);
    while (r < 0 && errno == EINTR);
    if (r > 0)
        return r;
    if (r < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) {
        wslay_event_set_error(ctx, WSLAY_ERR_WOULDBLOCK);
        return -1;
    }
    if (r == 0)
        ws->eof = true;
    else
        ws->sys_errno = errno;
    wslay_event_set_error(ctx, WSLAY_ERR_CALLBACK_FAILURE);
    return -1;
}

static ssize_t send_cb(wslay_event_context_ptr ctx, const uint8_t *data, size_t len, int flags,
                       void *user_data)
{
    cli_ws *ws = user_data;
    ssize_t r;
    do
        r = send(ws->fd, data, len, MSG_NOSIGNAL);
    while (r < 0 && errno == EINTR);
    if (r >= 0)
        return r;
    if (errno == EAGAIN || errno == EWOULDBLOCK) {
        wslay_event_set_error(ctx, WSLAY_ERR_WOULDBLOCK);
    } else {
        ws->sys_errno = errno;
        wslay_event_set_error(ctx, WSLAY_ERR_CALLBACK_FAILURE);
    }
    return -1;
}

static int genmask_cb(wslay_event_context_ptr ctx, uint8_t *buf, size_t len, void *user_data)
{
    /* getentropy() takes at most 256 bytes; wslay asks for 4. */
    while (len > 0) {
        size_t n = len > 256 ? 256 : len;
        if (getentropy(buf, n) != 0) {
            wslay_event_set_error(ctx, WSLAY_ERR_CALLBACK_FAILURE);
            return -1;
        }
        buf += n;
        len -= n;
    }
    return 0;
}

static void msg_cb(wslay_event_context_ptr ctx, const struct wslay_event_on_msg_recv_arg *arg,
                   void *user_data)
{
    cli_ws *ws = user_data;
    if (arg->opcode == WSLAY_CONNECTION_CLOSE) {
        ws->close_status = arg->status_code;
        return;
    }
    if (arg->opcode != WSLAY_TEXT_FRAME && arg->opcode != WSLAY_BINARY_FRAME)
        return;
    if (ws->qlen == ws->qcap) {
        size_t ncap = ws->qcap ? 2 * ws->qcap : 16;
        ws_qmsg *nq = malloc(ncap * sizeof *nq);
        if (!nq) {
            ws->nomem = true;
            return;
        }
        for (size_t i = 0; i < ws->qlen; i++)
            nq[i] = ws->q[(ws->qhead + i) % ws->qcap];
        free(ws->q);
        ws->q = nq;
        ws->qcap = ncap;
        ws->qhead = 0;
    }
    uint8_t *d = malloc(arg->msg_length + 1);
    if (!d) {
        ws->nomem = true;
        return;
    }
    memcpy(d, arg->msg, arg->msg_length);
    d[arg->msg_length] = 0; /* text messages can be used as C strings */
    ws_qmsg *m = &ws->q[(ws->qhead + ws->qlen) % ws->qcap];
    m->opcode = arg->opcode;
    m->data = d;
    m->len = arg->msg_length;
    ws->qlen++;
}

/* ---- connect and handshake ---- */

static int tcp_connect(const char *host, const char *port, int64_t deadline, char *err,
                       size_t errsize)
{
    struct addrinfo hints, *res = NULL;
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    int g = getaddrinfo(host, port, &hints, &res);
    if (g != 0) {
        seterr(err, errsize, "cannot resolve %s: %s", host, gai_strerror(g));
        return -1;
    }
    int fd = -1;
    const char *why = "no address";
    for (struct addrinfo *ai = res; ai; ai = ai->ai_next) {
        fd = socket(ai->ai_family, ai->ai_socktype | SOCK_NONBLOCK | SOCK_CLOEXEC, ai->ai_protocol);
        if (fd < 0) {
            why = strerror(errno);
            continue;
        }
        int rc = connect(fd, ai->ai_addr, ai->ai_addrlen);
        if (rc != 0 && errno == EINPROGRESS) {
            struct pollfd p = {fd, POLLOUT, 0};
            int pr;
            do
                pr = poll(&p, 1, left_ms(deadline));
            while (pr < 0 && errno == EINTR);
            if (pr == 0) {
                why = "connection timed out";
                close(fd);
                fd = -1;
                continue;
            }
            int soerr = 0;
            socklen_t sl = sizeof soerr;
            if (pr < 0 || getsockopt(fd, SOL_SOCKET, SO_ERROR, &soerr, &sl) != 0)
                soerr = errno;
            rc = soerr ? -1 : 0;
            errno = soerr;
        }
        if (rc == 0)
            break;
        why = strerror(errno);
        close(fd);
        fd = -1;
    }
    freeaddrinfo(res);
    if (fd < 0) {
        seterr(err, errsize, "%s", why);
        return -1;
    }
    int one = 1;
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    return fd;
}

static int send_all(int fd, const char *buf, size_t len, int64_t deadline)
{
    while (len > 0) {
        ssize_t r = send(fd, buf, len, MSG_NOSIGNAL);
        if (r > 0) {
            buf += r;
            len -= (size_t)r;
            continue;
        }
        if (r < 0 && errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)
            return CLI_WS_ESYS;
        struct pollfd p = {fd, POLLOUT, 0};
        int pr = poll(&p, 1, left_ms(deadline));
        if (pr == 0)
            return CLI_WS_ETIMEDOUT;
        if (pr < 0 && errno != EINTR)
            return CLI_WS_ESYS;
    }
    return 0;
}

/* Value of header `name` in the header block hdr (lines after the status
 * line), trimmed, into out. Returns 0 or -1 when absent. */
static int header_value(const char *hdr, const char *name, char *out, size_t size)
{
    size_t nl = strlen(name);
    for (const char *l = strstr(hdr, "\r\n"); l; l = strstr(l, "\r\n")) {
        l += 2;
        if (!strncasecmp(l, name, nl) && l[nl] == ':') {
            const char *v = l + nl + 1;
            while (*v == ' ' || *v == '\t')
                v++;
            const char *e = strstr(v, "\r\n");
            if (!e)
                e = v + strlen(v);
            while (e > v && (e[-1] == ' ' || e[-1] == '\t'))
                e--;
            size_t n = (size_t)(e - v);
            if (n >= size)
                n = size - 1;
            memcpy(out, v, n);
            out[n] = 0;
            return 0;
        }
    }
    return -1;
}

int cli_ws_connect(const char *host, const char *port, const char *target, int timeout_ms,
                   cli_ws **out, char *err, size_t errsize)
{
    int64_t deadline = timeout_ms < 0 ? -1 : now_ms() + timeout_ms;
    char *req = NULL, *resp = NULL;
    cli_ws *ws = calloc(1, sizeof *ws);
    if (!ws) {
        seterr(err, errsize, "out of memory");
        return CLI_WS_ENOMEM;
    }
    ws->fd = -1;
    int rc = CLI_WS_ESYS;
    ws->fd = tcp_connect(host, port, deadline, err, errsize);
    if (ws->fd < 0)
        goto fail;

    uint8_t raw[16];
    char key[32], want[29], got[64];
    if (getentropy(raw, sizeof raw) != 0) {
        seterr(err, errsize, "getentropy: %s", strerror(errno));
        goto fail;
    }
    EVP_EncodeBlock((unsigned char *)key, raw, sizeof raw);
    cli_ws_accept_key(key, want);

    size_t reqsize = strlen(host) + strlen(port) + strlen(target) + 256;
    req = malloc(reqsize);
    resp = malloc(WS_MAX_HEADER + 1);
    if (!req || !resp) {
        rc = CLI_WS_ENOMEM;
        seterr(err, errsize, "out of memory");
        goto fail;
    }
    bool v6 = strchr(host, ':') != NULL;
    int n = snprintf(req, reqsize,
                     "GET %s HTTP/1.1\r\nHost: %s%s%s:%s\r\nUpgrade: websocket\r\n"
                     "Connection: Upgrade\r\nSec-WebSocket-Key: %s\r\n"
                     "Sec-WebSocket-Version: 13\r\nUser-Agent: bonecap\r\n\r\n",
                     target, v6 ? "[" : "", host, v6 ? "]" : "", port, key);
    rc = send_all(ws->fd, req, (size_t)n, deadline);
    if (rc != 0) {
        seterr(err, errsize, "sending the upgrade request: %s",
               rc == CLI_WS_ETIMEDOUT ? "timed out" : strerror(errno));
        goto fail;
    }

    /* Read the answer up to the blank line; keep what follows for wslay. */
    size_t have = 0;
    char *end = NULL;
    while (!end) {
        if (have == WS_MAX_HEADER) {
            rc = CLI_WS_EHANDSHAKE;
            seterr(err, errsize, "HTTP answer header longer than %d bytes", WS_MAX_HEADER);
            goto fail;
        }
        ssize_t r = recv(ws->fd, resp + have, WS_MAX_HEADER - have, 0);
        if (r > 0) {
            have += (size_t)r;
            resp[have] = 0;
            end = strstr(resp, "\r\n\r\n");
            continue;
        }
        if (r == 0) {
            rc = CLI_WS_EHANDSHAKE;
            seterr(err, errsize, "server closed the connection during the handshake");
            goto fail;
        }
        if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) {
            rc = CLI_WS_ESYS;
            seterr(err, errsize, "%s", strerror(errno));
            goto fail;
        }
        struct pollfd p = {ws->fd, POLLIN, 0};
        int pr = poll(&p, 1, left_ms(deadline));
        if (pr == 0) {
            rc = CLI_WS_ETIMEDOUT;
            seterr(err, errsize, "no answer to the upgrade request");
            goto fail;
        }
    }
    size_t hlen = (size_t)(end - resp) + 4;
    end[2] = 0; /* keep the last header's CRLF for header_value() */
    rc = CLI_WS_EHANDSHAKE;
    if (strncmp(resp, "HTTP/1.1 101", 12) != 0 && strncmp(resp, "HTTP/1.0 101", 12) != 0) {
        char *eol = strstr(resp, "\r\n");
        if (eol)
            *eol = 0;
        seterr(err, errsize, "server answered \"%s\" instead of 101 Switching Protocols", resp);
        goto fail;
    }
    if (header_value(resp, "Sec-WebSocket-Accept", got, sizeof got) != 0) {
        seterr(err, errsize, "upgrade answer has no Sec-WebSocket-Accept");
        goto fail;
    }
    if (strcmp(got, want) != 0) {
        seterr(err, errsize, "Sec-WebSocket-Accept is \"%s\", expected \"%s\"", got, want);
        goto fail;
    }
    if (have > hlen) {
        ws->npre = have - hlen;
        ws->pre = malloc(ws->npre);
        if (!ws->pre) {
            rc = CLI_WS_ENOMEM;
            seterr(err, errsize, "out of memory");
            goto fail;
        }
        memcpy(ws->pre, resp + hlen, ws->npre);
    }

    struct wslay_event_callbacks cbs = {recv_cb, send_cb, genmask_cb, NULL, NULL, NULL, msg_cb};
    if (wslay_event_context_client_init(&ws->ctx, &cbs, ws) != 0) {
        rc = CLI_WS_ENOMEM;
        seterr(err, errsize, "out of memory");
        goto fail;
    }
    wslay_event_config_set_max_recv_msg_length(ws->ctx, WS_MAX_MSG);
    free(req);
    free(resp);
    *out = ws;
    return 0;

fail:
    free(req);
    free(resp);
    cli_ws_free(ws, 0);
    return rc;
}

/* ---- messages ---- */

static bool pop(cli_ws *ws, cli_ws_msg *msg)
{
    if (ws->qlen == 0)
        return false;
    ws_qmsg m = ws->q[ws->qhead];
    ws->qhead = (ws->qhead + 1) % ws->qcap;
    ws->qlen--;
    free(ws->cur);
    ws->cur = m.data;
    msg->opcode = m.opcode;
    msg->data = m.data;
    msg->len = m.len;
    return true;
}

/* Writes whatever wslay has queued; returns 0 or a negative code. */
static int flush_some(cli_ws *ws)
{
    if (wslay_event_want_write(ws->ctx) && wslay_event_send(ws->ctx) != 0)
        return CLI_WS_ESYS;
    return 0;
}

int cli_ws_recv(cli_ws *ws, int timeout_ms, cli_ws_msg *msg, char *err, size_t errsize)
{
    int64_t deadline = timeout_ms < 0 ? -1 : now_ms() + timeout_ms;
    for (;;) {
        if (pop(ws, msg))
            return 1;
        if (ws->nomem) {
            seterr(err, errsize, "out of memory for a message");
            return CLI_WS_ENOMEM;
        }
        if (wslay_event_get_close_received(ws->ctx) || ws->eof) {
            flush_some(ws); /* our close answer, best effort */
            if (ws->eof && !wslay_event_get_close_received(ws->ctx))
                seterr(err, errsize, "server closed the connection without a close frame");
            else
                seterr(err, errsize, "server closed the stream (status %u)",
                       (unsigned)ws->close_status);
            return CLI_WS_ECLOSED;
        }
        if (ws->opre == ws->npre) {
            struct pollfd p = {ws->fd, POLLIN, 0};
            if (wslay_event_want_write(ws->ctx))
                p.events |= POLLOUT;
            int pr = poll(&p, 1, left_ms(deadline));
            if (pr < 0 && errno == EINTR)
                return CLI_WS_EINTR;
            if (pr < 0) {
                seterr(err, errsize, "poll: %s", strerror(errno));
                return CLI_WS_ESYS;
            }
            if (pr == 0)
                return 0;
            if ((p.revents & POLLOUT) && flush_some(ws) != 0) {
                seterr(err, errsize, "send: %s", strerror(ws->sys_errno));
                return CLI_WS_ESYS;
            }
            if (!(p.revents & (POLLIN | POLLHUP | POLLERR)))
                continue;
        }
        int r = wslay_event_recv(ws->ctx);
        if (r != 0 && !ws->eof) {
            if (ws->sys_errno) {
                seterr(err, errsize, "recv: %s", strerror(ws->sys_errno));
                return CLI_WS_ESYS;
            }
            seterr(err, errsize, "malformed WebSocket frame from the server");
            return CLI_WS_EPROTO;
        }
        flush_some(ws); /* pong or close answers */
    }
}

int cli_ws_send(cli_ws *ws, int opcode, const void *data, size_t len, int timeout_ms)
{
    int64_t deadline = timeout_ms < 0 ? -1 : now_ms() + timeout_ms;
    struct wslay_event_msg m = {(uint8_t)opcode, data, len};
    if (wslay_event_queue_msg(ws->ctx, &m) != 0)
        return CLI_WS_EPROTO;
    while (wslay_event_want_write(ws->ctx)) {
        if (wslay_event_send(ws->ctx) != 0)
            return CLI_WS_ESYS;
        if (!wslay_event_want_write(ws->ctx))
            break;
        struct pollfd p = {ws->fd, POLLOUT, 0};
        int pr = poll(&p, 1, left_ms(deadline));
        if (pr == 0)
            return CLI_WS_ETIMEDOUT;
        if (pr < 0 && errno != EINTR)
            return CLI_WS_ESYS;
    }
    return 0;
}

void cli_ws_free(cli_ws *ws, int timeout_ms)
{
    if (!ws)
        return;
    if (ws->ctx && ws->fd >= 0 && !ws->eof && !wslay_event_get_close_sent(ws->ctx)) {
        int64_t deadline = now_ms() + (timeout_ms < 0 ? 0 : timeout_ms);
        if (wslay_event_queue_close(ws->ctx, WSLAY_CODE_NORMAL_CLOSURE, NULL, 0) == 0) {
            /* Send our close, then read until the server's close or the deadline. */
            while (wslay_event_want_write(ws->ctx) && left_ms(deadline) > 0) {
                if (wslay_event_send(ws->ctx) != 0)
                    break;
                if (wslay_event_want_write(ws->ctx)) {
                    struct pollfd p = {ws->fd, POLLOUT, 0};
                    if (poll(&p, 1, left_ms(deadline)) <= 0)
                        break;
                }
            }
            while (!wslay_event_get_close_received(ws->ctx) && !ws->eof && left_ms(deadline) > 0) {
                struct pollfd p = {ws->fd, POLLIN, 0};
                if (poll(&p, 1, left_ms(deadline)) <= 0)
                    break;
                if (wslay_event_recv(ws->ctx) != 0)
                    break;
                while (ws->qlen) { /* discard messages still in flight */
                    free(ws->q[ws->qhead].data);
                    ws->qhead = (ws->qhead + 1) % ws->qcap;
                    ws->qlen--;
                }
            }
        }
    }
    if (ws->ctx)
        wslay_event_context_free(ws->ctx);
    if (ws->fd >= 0)
        close(ws->fd);
    for (size_t i = 0; i < ws->qlen; i++)
        free(ws->q[(ws->qhead + i) % ws->qcap].data);
    free(ws->q);
    free(ws->cur);
    free(ws->pre);
    free(ws);
}
