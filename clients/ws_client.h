/* ws_client.h - a small poll-based WebSocket client (RFC 6455) for the
 * bonecap command-line tools.
 *
 * Plain TCP (no TLS). The handshake sends a random 16-byte
 * Sec-WebSocket-Key and checks the server's Sec-WebSocket-Accept against
 * base64(SHA-1(key + RFC GUID)) computed with OpenSSL's libcrypto. Framing,
 * masking (client frames are masked with fresh random keys), ping/pong and
 * the close handshake are wslay's. One thread uses one connection.
 *
 * Errors are returned as negative CLI_WS_* codes; the functions that can
 * fail for a reason worth showing also fill a caller buffer with one line
 * of text (no trailing newline) and never print. */
#ifndef BONECAP_CLIENTS_WS_CLIENT_H
#define BONECAP_CLIENTS_WS_CLIENT_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define CLI_WS_OK 0
#define CLI_WS_ESYS -1       /* socket call failed (errno text in the message) */
#define CLI_WS_EHANDSHAKE -2 /* the server did not complete the upgrade */
#define CLI_WS_EPROTO -3     /* a framing error reported by wslay */
#define CLI_WS_ECLOSED -4    /* the peer closed the connection */
#define CLI_WS_ETIMEDOUT -5  /* connect or handshake took too long */
#define CLI_WS_EINTR -6      /* a signal interrupted the wait */
#define CLI_WS_ENOMEM -7

const char *cli_ws_strerror(int code);

typedef struct cli_ws cli_ws;

/* Message opcodes handed to the caller (RFC 6455 values). */
#define CLI_WS_TEXT 1
#define CLI_WS_BINARY 2

typedef struct cli_ws_msg {
    int opcode;          /* CLI_WS_TEXT or CLI_WS_BINARY */
    const uint8_t *data; /* borrowed: valid until the next cli_ws_recv or cli_ws_free */
    size_t len;
} cli_ws_msg;

/* Connects to host:port, sends "GET target HTTP/1.1" (target is the path
 * with its query, e.g. "/stream?format=json") and waits at most timeout_ms
 * for the 101 answer. On success *out is a new connection the caller
 * releases with cli_ws_free(). On failure returns < 0, leaves *out
 * untouched and writes the reason into err[0..errsize). */
int cli_ws_connect(const char *host, const char *port, const char *target, int timeout_ms,
                   cli_ws **out, char *err, size_t errsize);

/* Waits at most timeout_ms (-1: forever) for the next complete text or
 * binary message, answering pings meanwhile. Returns 1 with *msg filled,
 * 0 on timeout, CLI_WS_EINTR when a signal arrived (the caller checks its
 * flag and calls again), CLI_WS_ECLOSED when the peer closed (err says with
 * which status), or another negative code with err filled. */
int cli_ws_recv(cli_ws *ws, int timeout_ms, cli_ws_msg *msg, char *err, size_t errsize);

/* Queues one message and writes it out (blocking up to timeout_ms).
 * Borrows data. Returns 0 or a negative code. */
int cli_ws_send(cli_ws *ws, int opcode, const void *data, size_t len, int timeout_ms);

/* Sends a close frame with status 1000 and waits at most timeout_ms for the
 * server's close (best effort), then closes the socket and frees. Accepts
 * NULL. */
void cli_ws_free(cli_ws *ws, int timeout_ms);

/* Sec-WebSocket-Accept for a key: base64(SHA-1(key GUID)), 28 characters
 * plus NUL into out. Exposed for tests and the test doubles. */
void cli_ws_accept_key(const char *key, char out[29]);

#endif
